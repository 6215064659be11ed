#!/usr/bin/env bash
# 2026-12-21 (eleventh session), issue 11: ../scenes-v2-uniform's step-1,400 weights (stopped
# there by hand) plan lateral manoeuvres well (69 % right side on the selection split) and brake
# without cause rarely (3.8 % of free roads) but collide 0.80 % of the time; the same short
# stops-weighted continuation that turned ../scenes-v2-mirror into ../scenes-v2-mirror-stops.
set -euo pipefail
D=${D:-/work/data3}
PY=${PY:-/work/venv-train/bin/python}
nohup "$PY" tools/train/train.py --base "$D/run8_step1400" --aux-state "$D/run8_state_at_kill.pt" \
    --data "$D/sft_train,$D/sft_train2" --out "$D/run9" --bevvlm-json models/default/bevvlm.json \
    --mirror --lateral-weight 2 --oversample stop_obstacle=3,stop_pedestrian=3,follow=2 \
    --steps 800 --max-time-min 26 --batch-size 16 --lr 2e-4 --warmup 20 --aux-weight 0.3 \
    --vision-aux-weight 0.5 --save-every 100 --threads 2 --seed 6 > "$D/run9.log" 2>&1 &
# As run: 800 steps in 23.6 min (11:44-12:10 UTC, nothing else running). Selection split
# (`bevvlm eval --model DIR --synth-count 400 --seed 88000 --no-baselines`, ./selection/final.json):
# L2 0.659 m, collision 0.563 %, lateral manoeuvres 52 % right / 4 % wrong side, braking without
# cause 15.0 % -- every figure no better than ../scenes-v2-mirror-stops's weights on the same
# split (0.646 / 0.389 % / 52 % / 0 % / 15.4 %): the trade-off curve did not move outward, so these
# weights were not kept (not committed; they were $D/run9/final).
