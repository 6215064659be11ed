#!/usr/bin/env bash
# 2026-12-25 (twenty-second session), issue 11, stage 1: the shipped weights' vision tower
# trained alone (tools/train/pretrain_vision.py: pooled head with grid-position embeddings and
# the ego status -> braking decision + the twelve ground-truth numbers, half of each batch
# mirrored) for 35 minutes on the v4 training export (8,000 scenes, seed 1000; data:
# ../scenes-v4-perception/command.sh), scored every 250 steps on the selection split (400
# scenes, seed 88000).
set -euo pipefail
D=${D:-/work/data6}
PY=${PY:-/work/venv-train/bin/python}
MIN=${MIN:-35}
OUT=${OUT:-$D/vpre}
nohup "$PY" tools/train/pretrain_vision.py --base models/default --data "$D/sft_train" \
    --val "$D/sft_sel88" --out "$OUT" --minutes "$MIN" --batch-size 32 --lr 5e-4 --head-lr 1e-3 \
    --eval-every 250 --threads 2 --seed 0 > "$OUT.log" 2>&1 &
