#!/usr/bin/env bash
# 2026-12-25 (twenty-second session), issue 11, stage 2: the VLM fine-tuned from the stage-1
# checkpoint (pretrain.sh: the shipped weights with the vision tower trained alone), the vision
# tower frozen so that its braking features stay, the language model learning to read them; the
# v4 recipe of ../scenes-v4-brake otherwise (braking head on the image positions, mirror,
# oversampled stop / follow scenes), learning rate 3e-4 (the image tokens changed under the
# language model).
set -euo pipefail
D=${D:-/work/data6}
PY=${PY:-/work/venv-train/bin/python}
MIN=${MIN:-60}
BASE=${BASE:-$D/vpre/base}
OUT=${OUT:-$D/run_vpre}
nohup "$PY" tools/train/train.py --base "$BASE" --data "$D/sft_train" --val "$D/sft_val" \
    --eval-count 50 --eval-every 100000 --out "$OUT" --bevvlm-json "$D/cfg/bevvlm.json" \
    --mirror --lateral-weight 2 --oversample stop_obstacle=2,stop_pedestrian=2,follow=2 \
    --aux-weight 0.3 --vision-aux-weight 0.5 --brake-aux-weight 1.0 --freeze-vision \
    --steps 100000 --max-time-min "$MIN" --batch-size 16 --lr 3e-4 --warmup 30 \
    --save-every 100 --snapshot-every 800 --threads 2 --seed 23 > "$OUT.log" 2>&1 &
