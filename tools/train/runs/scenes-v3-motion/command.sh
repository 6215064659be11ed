#!/usr/bin/env bash
# 2026-12-25 (seventeenth session), issue 11: the v3 generator's agent-motion plane
# (clamp(vx / 5 m/s, -3, 3), 0 standing; v2 squeezed it into 0.1 .. 1.0 so that a stopped car
# and one at 10 m/s differed by 8 of 255 in red only once projected, see `synth::raster::MOTION`).
# Warm start from the shipped weights; the shipped PCA basis and bevvlm.json are kept, so roads
# and markings have exactly the colours the model was trained on and only the agents change.
# Data outside the repository in $D.
set -euo pipefail
D=${D:-/work/data4}
B=${B:-target/release/bevvlm}
PY=${PY:-/work/venv-train/bin/python}
mkdir -p "$D/cfg"
cp models/default/bevvlm.json models/default/pca_basis.safetensors "$D/cfg/"
"$B" export-sft --synth-count 200 --seed 777 --out "$D/sft_val" --model-config "$D/cfg/bevvlm.json" \
    --pca-basis "$D/cfg/pca_basis.safetensors" --jobs 2
"$B" export-sft --synth-count 8000 --seed 1000 --out "$D/sft_train" --model-config "$D/cfg/bevvlm.json" \
    --pca-basis "$D/cfg/pca_basis.safetensors" --jobs 2
nohup "$PY" tools/train/train.py --base models/default --data "$D/sft_train" --val "$D/sft_val" \
    --eval-count 50 --eval-every 100000 --out "$D/run" --bevvlm-json "$D/cfg/bevvlm.json" \
    --mirror --lateral-weight 2 --oversample stop_obstacle=2,stop_pedestrian=2,follow=2 \
    --aux-weight 0.3 --vision-aux-weight 0.5 \
    --steps 100000 --max-time-min 85 --batch-size 16 --lr 3e-4 --warmup 30 \
    --save-every 100 --snapshot-every 400 --threads 2 --seed 17 > "$D/run.log" 2>&1 &
