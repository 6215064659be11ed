#!/usr/bin/env bash
# The exact commands of the scenes-v2 retraining of models/default (run from the repo root).
# Data lives outside the repository in $D; the run directory is $D/run.
set -euo pipefail
D=${D:-/work/data2}
B=${B:-target/release/bevvlm}
PY=${PY:-/work/venv-train/bin/python}
mkdir -p "$D/cfg"
# 1. PCA basis on the first 256 scenes of the training split (seed 1000), v2 generator.
"$B" synth --out "$D/train_pcafit" --count 256 --seed 1000
"$B" fit-pca --data "$D/train_pcafit" --out "$D/cfg/pca_basis.safetensors"
# 2. bevvlm.json: the previous model's (same prompt, image 224 px, +-50 m), new PCA basis.
cp models/default/bevvlm.json "$D/cfg/bevvlm.json"
# 3. SFT exports: 200 validation scenes (seed 777), 8000 training scenes (seed 1000).
"$B" export-sft --synth-count 200 --seed 777 --out "$D/sft_val" --model-config "$D/cfg/bevvlm.json" \
    --pca-basis "$D/cfg/pca_basis.safetensors" --jobs 2
"$B" export-sft --synth-count 8000 --seed 1000 --out "$D/sft_train" --model-config "$D/cfg/bevvlm.json" \
    --pca-basis "$D/cfg/pca_basis.safetensors" --jobs 2
# 4. Training: warm start from the previous embedded model (v1 scenes), 65 min wall, time-based
#    cosine schedule, 2 CPU threads.
nohup "$PY" tools/train/train.py --base models/default --data "$D/sft_train" --val "$D/sft_val" \
    --eval-count 50 --eval-every 800 --out "$D/run" --bevvlm-json "$D/cfg/bevvlm.json" \
    --steps 100000 --max-time-min 65 --batch-size 16 --lr 1e-3 --warmup 50 \
    --save-every 100 --snapshot-every 400 --threads 2 --seed 0 > "$D/run.log" 2>&1 &
