#!/usr/bin/env bash
# 2026-12-21 (eleventh session), issue 11: a continuation of ../scenes-v2-mirror-stops's
# weights (lateral manoeuvres 38 % right side, collision 0.383 %) with the scenario mix of the
# held-out evaluation (uniform over the eight kinds: no oversampling), mirrored pairs, lateral
# tokens 2x and a lower learning rate. The two previous runs drew some kinds 2-3x and the
# planner's priors followed the mix: the lateral run braked too little, the stops run brakes
# where nothing is ahead in its lane (10 of the 63 held-out straight scenes planned 8-16 m
# short at 3 s; the lateral run: 5).
set -euo pipefail
D=${D:-/work/data3}
PY=${PY:-/work/venv-train/bin/python}
nohup "$PY" tools/train/train.py --base "$D/run7/final" --aux-state "$D/run7/checkpoint/state.pt" \
    --data "$D/sft_train,$D/sft_train2" --out "$D/run8" --bevvlm-json models/default/bevvlm.json \
    --mirror --lateral-weight 2 \
    --steps 2800 --max-time-min 95 --batch-size 16 --lr 3e-4 --warmup 30 --aux-weight 0.3 \
    --vision-aux-weight 0.5 --save-every 100 --snapshot-every 700 --threads 2 --seed 5 \
    > "$D/run8.log" 2>&1 &
# As run: started 10:47 UTC; paused (SIGSTOP) for builds and the selection evaluations, stopped by
# hand at step 1,420 (11:43, 56 min wall) because the selection split showed the planner moving
# along one trade-off, not improving on it: braking without cause 15.4 % -> 5.8 % -> 3.8 %
# (stops-weighted start, step 700, step 1,400) while collisions rose 0.39 % -> 0.63 % -> 0.80 %.
# The step-1,400 snapshot ($D/run8/latest at step 1,400 = ./candidate/model.safetensors) with the
# checkpoint state of the same step is the base of ../scenes-v2-uniform-stops.
# Selection split (never trained on, not the held-out 99000): `bevvlm eval --model DIR
# --synth-count 400 --seed 88000 --no-baselines` -> ./selection/*.json.
