#!/usr/bin/env bash
# 2026-12-21 (fourteenth session), issue 11: the 336-px run (../scenes-v2-336, 800 steps, worse
# than the shipped 224-px weights on every column of the selection split) continued for as long
# as the session allows, to see whether more steps at 336 px recover and pass the 224-px
# lineage: same data (8,000 v2 scenes of seed 1000 exported at 336 px, see
# ../scenes-v2-336/command.sh), same mix, its weights and auxiliary heads as the start, a new
# cosine schedule from 2e-4, another seed (batch order), bf16 autocast, 2 threads, Zen 4 EPYC.
set -euo pipefail
D=${D:-/work/data3}
PY=${PY:-/work/venv-train/bin/python}
nohup "$PY" tools/train/train.py --base "$D/run10/final" --aux-state "$D/run10/checkpoint/state.pt" \
    --data "$D/sft336_train" --out "$D/run11" --bevvlm-json "$D/m336/bevvlm.json" \
    --mirror --lateral-weight 2 --oversample stop_obstacle=3,stop_pedestrian=3,follow=2 \
    --steps 3000 --max-time-min 58 --batch-size 16 --lr 2e-4 --warmup 20 --aux-weight 0.3 \
    --vision-aux-weight 0.5 --save-every 100 --threads 2 --seed 8 --bf16 > "$D/run11.log" 2>&1 &
