#!/usr/bin/env bash
# The exact commands of the 2026-12-20 continuation of models/default on v2 scenes (issue 11),
# run from the repo root on a 2-core AMD EPYC (AVX2, no AVX-512 / AMX: f32 training).
# Data lives outside the repository in $D; the run directory is $D/run.
set -euo pipefail
D=${D:-/work/data3}
B=${B:-target/release/bevvlm}
PY=${PY:-/work/venv-train/bin/python}
# 1. SFT exports with the shipped model's bevvlm.json and frozen PCA basis (unchanged):
#    200 validation scenes (seed 777, the same as the previous run's), 12000 training scenes
#    (seed 1000: 1.5x as many as before; export runs at ~15 scenes/s here). Held-out evaluation seed 99000 is never used here.
"$B" export-sft --synth-count 200 --seed 777 --out "$D/sft_val" --model-config models/default/bevvlm.json \
    --pca-basis models/default/pca_basis.safetensors --jobs 2
"$B" export-sft --synth-count 12000 --seed 1000 --out "$D/sft_train" --model-config models/default/bevvlm.json \
    --pca-basis models/default/pca_basis.safetensors --jobs 2
# 2. Training: warm start from the shipped model, auxiliary waypoint regression on (weight 0.3),
#    cosine schedule over the steps (the 150-min time limit is only a guard; the run was paused
#    with SIGSTOP while code was built and benchmarked), 2 CPU threads. Steps 1-700 ran with
#    --steps 2200; the run was then stopped and resumed from its step-700 checkpoint with
#    --steps 1500 (same flags plus --resume; the cosine jumps from 30 % to 45 % of its course)
#    because the steps took 1.6-2.1 s instead of the expected 1.5 s on this AMD EPYC.
nohup "$PY" tools/train/train.py --base models/default --data "$D/sft_train" --val "$D/sft_val" \
    --eval-count 50 --eval-every 1500 --out "$D/run" --bevvlm-json models/default/bevvlm.json \
    --steps 2200 --max-time-min 150 --batch-size 16 --lr 1e-3 --warmup 50 --aux-weight 0.3 \
    --save-every 100 --snapshot-every 500 --threads 2 --seed 1 > "$D/run.log" 2>&1
# 3. (as run) after step 700:
# nohup "$PY" tools/train/train.py ...the same flags but --steps 1500... --resume > "$D/run_part2.log" 2>&1 &
