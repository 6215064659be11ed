#!/usr/bin/env bash
# 2026-12-25 (twenty-second session), issue 11: the decision pressures of finetune_decision.sh
# (--decision-token-weight 5, --decision-aux-weight 1) on the shipped weights themselves
# (their own vision tower, trainable), to separate them from stage 1's changed image tokens;
# otherwise the braking-head run's recipe (../scenes-v4-brake), 28 minutes.
set -euo pipefail
D=${D:-/work/data6}
PY=${PY:-/work/venv-train/bin/python}
MIN=${MIN:-28}
OUT=${OUT:-$D/run_dship}
nohup "$PY" tools/train/train.py --base models/default --data "$D/sft_train" --val "$D/sft_val" \
    --eval-count 50 --eval-every 100000 --out "$OUT" --bevvlm-json "$D/cfg/bevvlm.json" \
    --mirror --lateral-weight 2 --oversample stop_obstacle=2,stop_pedestrian=2,follow=2 \
    --aux-weight 0.3 --vision-aux-weight 0.5 --brake-aux-weight 1.0 \
    --decision-aux-weight 1.0 --decision-token-weight 5 \
    --steps 100000 --max-time-min "$MIN" --batch-size 16 --lr 1.5e-4 --warmup 30 \
    --save-every 100 --snapshot-every 100000 --threads 2 --seed 25 > "$OUT.log" 2>&1 &
