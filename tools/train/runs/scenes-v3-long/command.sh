#!/usr/bin/env bash
# 2026-12-25 (eighteenth session), issue 11: the 85-minute v3 candidate
# (tools/train/runs/scenes-v3-motion/candidate/) continued on the same 8,000 v3 scenes
# (seed 1000, exported by ../scenes-v3-motion/command.sh into $D/sft_train), same mix
# (stops and follow 2x, mirror, lateral 2x, aux 0.3, vision aux 0.5), lr re-warmed to 3e-4,
# cosine over a 115-minute budget. The shipped PCA basis and bevvlm.json are kept.
set -euo pipefail
D=${D:-/work/data4}
PY=${PY:-/work/venv-train/bin/python}
BASE=${BASE:-/work/base_cand}   # models/default/ with candidate/model.safetensors in place
nohup "$PY" tools/train/train.py --base "$BASE" --data "$D/sft_train" --val "$D/sft_val" \
    --eval-count 50 --eval-every 100000 --out "$D/run_long" --bevvlm-json "$D/cfg/bevvlm.json" \
    --mirror --lateral-weight 2 --oversample stop_obstacle=2,stop_pedestrian=2,follow=2 \
    --aux-weight 0.3 --vision-aux-weight 0.5 \
    --steps 100000 --max-time-min 115 --batch-size 16 --lr 3e-4 --warmup 30 \
    --save-every 100 --snapshot-every 800 --threads 2 --seed 18 > "$D/run_long.log" 2>&1 &
