#!/usr/bin/env bash
# 2026-12-21 (tenth session), issue 11: a short continuation of ../scenes-v2-mirror's step-2,500
# snapshot, because that model plans lateral manoeuvres from the picture (57 % of the held-out
# curve / lane-change scenes on the right side, 0 % wrong) but collides 2.2x as often as the
# shipped weights, in the stop and follow scenarios (it brakes less). Same data and
# augmentation; the stop / follow scenarios drawn more often, lower learning rate, 19 minutes.
set -euo pipefail
D=${D:-/work/data3}
PY=${PY:-/work/venv-train/bin/python}
nohup "$PY" tools/train/train.py --base "$D/run6/step2500" --aux-state "$D/run6/checkpoint/state.pt" \
    --data "$D/sft_train,$D/sft_train2" --out "$D/run7" --bevvlm-json models/default/bevvlm.json \
    --mirror --lateral-weight 3 --oversample stop_obstacle=3,stop_pedestrian=3,follow=2 \
    --steps 700 --max-time-min 19 --batch-size 16 --lr 2e-4 --warmup 20 --aux-weight 0.3 \
    --vision-aux-weight 0.5 --save-every 100 --threads 2 --seed 4 > "$D/run7.log" 2>&1
# As run: 662 steps in 19.0 min (started 09:32 UTC, the time budget ended it); nothing else ran
# but the last minutes' file copies. Output $D/run7/final = ./candidate/model.safetensors (with
# models/default's other files).
