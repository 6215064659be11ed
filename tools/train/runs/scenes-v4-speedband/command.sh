#!/usr/bin/env bash
# 2026-12-25 (twentieth session), issue 11: the shipped weights' false braking on free road is
# 2-4 % below 6 m/s and 33-38 % between 9 and 18 m/s (stop scenes exist only up to 16 m/s), and
# the v4 runs' mix (stops and follow 2x) raises the share of stop scenes among the 9-18 m/s
# training examples from the generator's 33 % to 44 %. This run keeps that mix and also repeats
# the straight / curve / lane-change examples at 9-18 m/s (train.py --oversample NAME@LO-HI=K),
# which brings the share back to 33 %. Otherwise the v4 run's recipe (../scenes-v4-shipped),
# from the shipped weights, on the v4 data of ../scenes-v4/export.sh (same $D).
set -euo pipefail
D=${D:-/work/data5}
PY=${PY:-/work/venv-train/bin/python}
MIN=${MIN:-55}
OUT=${OUT:-$D/run_speedband}
nohup "$PY" tools/train/train.py --base models/default --data "$D/sft_train" --val "$D/sft_val" \
    --eval-count 50 --eval-every 100000 --out "$OUT" --bevvlm-json "$D/cfg/bevvlm.json" \
    --mirror --lateral-weight 2 \
    --oversample stop_obstacle=2,stop_pedestrian=2,follow=2,straight@9-18=2,curve@9-18=2,lane_change@9-18=2 \
    --aux-weight 0.3 --vision-aux-weight 0.5 \
    --steps 100000 --max-time-min "$MIN" --batch-size 16 --lr 1.5e-4 --warmup 30 \
    --save-every 100 --snapshot-every 800 --threads 2 --seed 21 > "$OUT.log" 2>&1 &
