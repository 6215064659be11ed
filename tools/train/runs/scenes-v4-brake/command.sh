#!/usr/bin/env bash
# 2026-12-25 (twenty-first session), issue 11: the v4 run's recipe (../scenes-v4-shipped, from
# the shipped weights, same seed and learning rate) plus a training-only braking decision read
# from the image positions (train.py --brake-aux-weight, BrakeAux: per-token features pooled by
# mean and max, with the ego status, to "the ground truth brakes"), for 45 minutes. The shipped
# weights' braking decision agrees with the ground truth as often as never braking does (75.8 vs
# 76.1 % of the selection split's scenes, tools/train/braking.py), and a small CNN learns it from
# the same pictures (80-81 %, tools/train/probe_cnn.py). Data: ../scenes-v4-perception/command.sh
# (the v4 export with agents; only meta.jsonl differs from ../scenes-v4/export.sh's).
set -euo pipefail
D=${D:-/work/data6}
PY=${PY:-/work/venv-train/bin/python}
MIN=${MIN:-45}
OUT=${OUT:-$D/run_brake}
nohup "$PY" tools/train/train.py --base models/default --data "$D/sft_train" --val "$D/sft_val" \
    --eval-count 50 --eval-every 100000 --out "$OUT" --bevvlm-json "$D/cfg/bevvlm.json" \
    --mirror --lateral-weight 2 --oversample stop_obstacle=2,stop_pedestrian=2,follow=2 \
    --aux-weight 0.3 --vision-aux-weight 0.5 --brake-aux-weight 1.0 \
    --steps 100000 --max-time-min "$MIN" --batch-size 16 --lr 1.5e-4 --warmup 30 \
    --save-every 100 --snapshot-every 800 --threads 2 --seed 20 > "$OUT.log" 2>&1 &
