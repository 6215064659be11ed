#!/usr/bin/env bash
# 2026-12-25 (eighteenth session), issue 11: continue ../scenes-v3-long (stopped once v4 data
# existed) on the v4 scenes of export.sh: model, auxiliary heads and AdamW moments resumed from
# its last checkpoint, same mix; the cosine restarts at 2e-4 (about where the v3 run was) over
# the time left.
set -euo pipefail
D=${D:-/work/data5}
PY=${PY:-/work/venv-train/bin/python}
FROM=${FROM:-/work/data4/run_long}
MIN=${MIN:-65}
mkdir -p "$D/run_v4"
cp -r "$FROM/checkpoint" "$D/run_v4/"
nohup "$PY" tools/train/train.py --base /work/base_cand --data "$D/sft_train" --val "$D/sft_val" \
    --eval-count 50 --eval-every 100000 --out "$D/run_v4" --bevvlm-json "$D/cfg/bevvlm.json" \
    --mirror --lateral-weight 2 --oversample stop_obstacle=2,stop_pedestrian=2,follow=2 \
    --aux-weight 0.3 --vision-aux-weight 0.5 \
    --steps 100000 --max-time-min "$MIN" --batch-size 16 --lr 2e-4 --warmup 30 \
    --save-every 100 --snapshot-every 800 --threads 2 --seed 19 --resume > "$D/run_v4.log" 2>&1 &
