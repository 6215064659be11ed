#!/usr/bin/env bash
# The exact command of the 2026-12-21 (tenth session) continuation for issue 11, run from the
# repo root on the 2-core AMD EPYC (AVX2, f32 training). Warm start from the picture-aux
# candidate (../scenes-v2-vaux: its final model dir, and its trained VisionAux / AuxHead
# weights from that run's checkpoint), the same 20,000 v2 training scenes (seeds 1000 and 2000)
# and validation scenes (seed 777); the held-out evaluation seed 99000 is never used here.
#
# Why: on the validation scenes the candidate planned y = 0.00 at every waypoint of every
# curve and lane-change scene (25 of 25 lane changes, all curves: it brakes for the blocked
# lane instead of changing lanes); lateral motion came only from the turn commands. So:
#   --mirror              every batch is 8 scenes and the same 8 mirrored left-right, so the
#                         side of a lateral manoeuvre can only be read from the picture;
#   --lateral-weight 3    the y-value tokens of examples with a lateral manoeuvre count 3x;
#   --oversample          curve and lane_change drawn 3x per epoch, stop_obstacle 2x.
set -euo pipefail
D=${D:-/work/data3}
PY=${PY:-/work/venv-train/bin/python}
# As run, the warm start was read from $D/run4 (the picture-aux run's own output). From the
# repository alone: $D/run4/final = models/default as of commit 48ebc86 with
# ../scenes-v2-vaux/candidate/model.safetensors; the aux heads are also in
# ../scenes-v2-vaux/candidate/aux_heads.pt (the "aux" / "vaux" entries of that checkpoint).
nohup "$PY" tools/train/train.py --base "$D/run4/final" --aux-state "$D/run4/checkpoint/state.pt" \
    --data "$D/sft_train,$D/sft_train2" --val "$D/sft_val" --eval-count 100 --eval-every 1500 \
    --out "$D/run6" --bevvlm-json models/default/bevvlm.json \
    --mirror --lateral-weight 3 --oversample curve=3,lane_change=3,stop_obstacle=2 \
    --steps 4000 --max-time-min 100 --batch-size 16 --lr 5e-4 --warmup 50 --aux-weight 0.3 \
    --vision-aux-weight 0.5 --save-every 100 --snapshot-every 500 --threads 2 --seed 3 > "$D/run6.log" 2>&1
# As run: started 07:57 UTC; steps 100-170 ran at 9-11 s (a build and the test suite shared the
# two cores; the run was SIGSTOPped for 1.5 min of them); otherwise 1.5-1.8 s per step. Stopped
# by hand at 09:18 right after the step-2,500 snapshot ($D/run6/latest, lr 5.5e-5 of the 2.5e-5
# floor; 83 min wall) to leave the session time to evaluate: the evaluated weights (./candidate/, not
# shipped) are that snapshot.
