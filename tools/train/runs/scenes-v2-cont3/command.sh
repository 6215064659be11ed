#!/usr/bin/env bash
# The exact commands of the 2026-12-20 (sixth session) continuation of models/default on the
# same v2 exports as scenes-v2-long (issue 11), 2-core AMD EPYC (AVX2, no AMX: f32 training).
# Data lives outside the repository in $D (exports: see ../scenes-v2-long/command.sh, unchanged).
set -euo pipefail
D=${D:-/work/data3}
PY=${PY:-/work/venv-train/bin/python}
# Steps 1-300 were scheduled for 2000 steps (peak lr 5e-4); the run was stopped at step 300 to
# free the machine for the paper-scale benchmarks and resumed from its step-300 checkpoint with
# --steps 700 (the cosine jumps from 11 % to 43 % of its course), same flags plus --resume.
nohup "$PY" tools/train/train.py --base models/default --data "$D/sft_train" --val "$D/sft_val" \
    --eval-count 50 --eval-every 1000 --out "$D/run3" --bevvlm-json models/default/bevvlm.json \
    --steps 2000 --max-time-min 110 --batch-size 16 --lr 5e-4 --warmup 30 --aux-weight 0.3 \
    --save-every 100 --snapshot-every 500 --threads 2 --seed 2 > "$D/run3.log" 2>&1
# after step 300:
# nohup "$PY" tools/train/train.py ...the same flags but --steps 700... --resume > "$D/run3_part2.log" 2>&1 &
