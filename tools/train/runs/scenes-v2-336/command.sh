#!/usr/bin/env bash
# 2026-12-21 (eleventh session), issue 11: the first steps of the shipped weights at 336 px
# (144 image tokens, a vision patch 4.7 m instead of 6.25 m), to test whether reading which lane
# a car ahead is in limits the planner (README, "One trade-off, not a better planner"). Demo cost
# at 336 px: 216-301 ms per plan (224 px: 107-174). The vision tower's position handling is
# rotary, so the checkpoint runs at any size; the auxiliary heads start fresh (the image-position
# head has 144 inputs now). Same mix as the shipped weights' last run.
# 2026-12-21 (twelfth session): the eleventh session's run of this (12,000 scenes, 2 s / step on
# an AVX2 EPYC, loss 0.52 -> 0.39 by step 340) was lost with its machine; run again on 8,000
# scenes (a 1,000-step run at batch 16 with --mirror sees 8,000 distinct scenes), on a Zen 4
# EPYC (AVX512-BF16), with bf16 autocast (below).
set -euo pipefail
D=${D:-/work/data3}
PY=${PY:-/work/venv-train/bin/python}
# 1. the data at 336 px (m336 = models/default with "image_size": 336 in bevvlm.json)
# cp -r models/default "$D/m336" && sed -i 's/"image_size": 224/"image_size": 336/' "$D/m336/bevvlm.json"
# bevvlm export-sft --synth-count 200 --seed 777 --model-config "$D/m336" --out "$D/sft336_val" --jobs 2
# bevvlm export-sft --synth-count 8000 --seed 1000 --model-config "$D/m336" --out "$D/sft336_train" --jobs 2
# 2. training
nohup "$PY" tools/train/train.py --base models/default --data "$D/sft336_train" \
    --out "$D/run10" --bevvlm-json "$D/m336/bevvlm.json" \
    --mirror --lateral-weight 2 --oversample stop_obstacle=3,stop_pedestrian=3,follow=2 \
    --steps 1200 --max-time-min 42 --batch-size 16 --lr 3e-4 --warmup 30 --aux-weight 0.3 \
    --vision-aux-weight 0.5 --save-every 100 --threads 2 --seed 7 --bf16 > "$D/run10.log" 2>&1 &
# bf16 autocast: 30-step trials on the Zen 4 EPYC, same command, a test build running beside
# them: 1.31 s / step with --bf16, 2.30 s / step f32; loss at step 20 0.4574 vs 0.4561.
