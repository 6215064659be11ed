#!/usr/bin/env bash
# 2026-12-25 (nineteenth session), issue 11: a short stops-weighted continuation of this
# directory's candidate (stops 3x as in the shipped run, follow 2x, lr 1e-4, 20 min), to see
# whether it keeps the lower L2 and gets the collisions back. $BASE: models/default with
# model.safetensors replaced by candidate/model.safetensors.
set -euo pipefail
D=${D:-/work/data5}
PY=${PY:-/work/venv-train/bin/python}
BASE=${BASE:-/work/base_v4}
MIN=${MIN:-20}
nohup "$PY" tools/train/train.py --base "$BASE" --data "$D/sft_train" --val "$D/sft_val" \
    --eval-count 50 --eval-every 100000 --out "$D/run_stops" --bevvlm-json "$D/cfg/bevvlm.json" \
    --mirror --lateral-weight 2 --oversample stop_obstacle=3,stop_pedestrian=3,follow=2 \
    --aux-weight 0.3 --vision-aux-weight 0.5 \
    --steps 100000 --max-time-min "$MIN" --batch-size 16 --lr 1e-4 --warmup 10 \
    --save-every 100 --snapshot-every 100000 --threads 2 --seed 21 > "$D/run_stops.log" 2>&1 &
