#!/usr/bin/env bash
# 2026-12-25 (eighteenth session), issue 11: v4 scenes (the agent-motion plane shows each
# agent's velocity at t = 0, and oncoming agents negative instead of as standing; see
# `synth::raster::MOTION`). Same seeds as v3 (training 1000, validation 777), the shipped
# PCA basis and bevvlm.json. Data outside the repository in $D.
set -euo pipefail
D=${D:-/work/data5}
B=${B:-target/release/bevvlm}
mkdir -p "$D/cfg"
cp models/default/bevvlm.json models/default/pca_basis.safetensors "$D/cfg/"
"$B" export-sft --synth-count 200 --seed 777 --out "$D/sft_val" --model-config "$D/cfg/bevvlm.json" \
    --pca-basis "$D/cfg/pca_basis.safetensors" --jobs 2
"$B" export-sft --synth-count 8000 --seed 1000 --out "$D/sft_train" --model-config "$D/cfg/bevvlm.json" \
    --pca-basis "$D/cfg/pca_basis.safetensors" --jobs 2
