#!/usr/bin/env bash
# 2026-12-25, after command.sh: the v3 run's final weights continued with the stop scenes drawn 3x
# and follow 2x (as the shipped scenes-v2-mirror-stops run did for the v2 lineage), lr 2e-4,
# an 18-minute budget (what was left of the session).
set -euo pipefail
D=${D:-/work/data4}
PY=${PY:-/work/venv-train/bin/python}
nohup "$PY" tools/train/train.py --base "$D/run/final" --aux-state "$D/run/checkpoint/state.pt" \
    --data "$D/sft_train" --out "$D/run_stops" --bevvlm-json "$D/cfg/bevvlm.json" \
    --mirror --lateral-weight 2 --oversample stop_obstacle=3,stop_pedestrian=3,follow=2 \
    --aux-weight 0.3 --vision-aux-weight 0.5 \
    --steps 100000 --max-time-min 18 --batch-size 16 --lr 2e-4 --warmup 20 \
    --save-every 100 --threads 2 --seed 18 > "$D/run_stops.log" 2>&1 &
