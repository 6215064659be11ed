#!/usr/bin/env bash
# 2026-12-25 (nineteenth session), issue 11: the v3 -> v4 continuation (../scenes-v4/command.sh)
# was lost with its machine (checkpoint and data outside the repository). This run warm-starts
# from the shipped weights instead, at a lower peak learning rate (1.5e-4: the v3 run's 3e-4 warm
# start first moved away from them, selection L2 0.743 m at step 800), on the v4 scenes of
# ../scenes-v4/export.sh (run that first, same $D), same mix as the v3 runs.
set -euo pipefail
D=${D:-/work/data5}
PY=${PY:-/work/venv-train/bin/python}
MIN=${MIN:-70}
nohup "$PY" tools/train/train.py --base models/default --data "$D/sft_train" --val "$D/sft_val" \
    --eval-count 50 --eval-every 100000 --out "$D/run" --bevvlm-json "$D/cfg/bevvlm.json" \
    --mirror --lateral-weight 2 --oversample stop_obstacle=2,stop_pedestrian=2,follow=2 \
    --aux-weight 0.3 --vision-aux-weight 0.5 \
    --steps 100000 --max-time-min "$MIN" --batch-size 16 --lr 1.5e-4 --warmup 30 \
    --save-every 100 --snapshot-every 800 --threads 2 --seed 20 > "$D/run.log" 2>&1 &
