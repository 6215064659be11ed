#!/usr/bin/env bash
# Reproduces a models/default from scratch: data, PCA basis, tokenizer, export, training,
# evaluation, model dir. The scenes are those of the current generator (v2 since issue 11). The
# shipped weights are a warm start instead: tools/train/runs/scenes-v2/command.sh.
#
#   bash tools/train/make_default.sh            # from the repository root; CPU, ~2 h on 2 cores
#
# Environment: DATA (default /work/data, kept outside the repository), PY (default .venv/bin/python),
# TRAIN_ARGS (extra train.py flags), MINUTES (training time budget; 0 = step-based only).
set -euo pipefail
DATA=${DATA:-/work/data}
PY=${PY:-.venv/bin/python}
BIN=${BIN:-target/release/bevvlm}
OUT=models/default
mkdir -p "$DATA/cfg"

cargo build --release

# 1. The PCA basis, fitted on the first 256 scenes of the training split (seed 1000).
"$BIN" synth --out "$DATA/train_pcafit" --count 256 --seed 1000
"$BIN" fit-pca --data "$DATA/train_pcafit" --out "$DATA/cfg/pca_basis.safetensors"

# 2. bevvlm.json (image 224 px = 64 image tokens, +-50 m, 2 decimals, ranges covering the GT).
cat > "$DATA/cfg/bevvlm.json" <<'EOF'
{
  "format": "bevvlm-model/v1",
  "model_id": "bevvlm/synth-qwen2.5-vl-tiny",
  "image_size": 224,
  "extent_m": 50.0,
  "pca_basis": "pca_basis.safetensors",
  "prompt_template": "BEV-HD map, ego at the centre facing right. Speed {speed} m/s, acceleration {accel} m/s2, yaw rate {yaw_rate} rad/s, command: {command}. Plan six (x, y) waypoints, 0.5 s apart.",
  "output": { "decimals": 2, "x_range": [-10.0, 80.0], "y_range": [-40.0, 40.0] },
  "max_new_tokens": 96,
  "kinematics": { "max_speed_mps": 30.0, "max_accel_mps2": 10.0, "max_lateral_step_m": 4.0,
                  "max_backward_step_m": 0.05 }
}
EOF

# 3. Tokenizer (byte-level BPE, one token per digit / punctuation, Qwen special tokens).
"$PY" tools/train/build_tokenizer.py --out tools/train/tokenizer.json --bevvlm-json "$DATA/cfg/bevvlm.json"

# 4. SFT exports: 10000 training scenes (split seed 1000) and 200 held-out scenes (seed 777).
"$BIN" export-sft --synth-count 200 --seed 777 --out "$DATA/sft_val" --model-config "$DATA/cfg/bevvlm.json" --jobs 2
"$BIN" export-sft --synth-count 10000 --seed 1000 --out "$DATA/sft_train" --model-config "$DATA/cfg/bevvlm.json" --jobs 2

# 5. Training (see models/default/README.md for the run that produced the shipped weights).
"$PY" tools/train/train.py --data "$DATA/sft_train" --val "$DATA/sft_val" --eval-count 50 --eval-every 300 \
    --out "$DATA/run" --tokenizer tools/train/tokenizer.json --bevvlm-json "$DATA/cfg/bevvlm.json" \
    --steps 1600 --batch-size 8 --lr 1.5e-3 --warmup 50 --save-every 100 --threads 2 --seed 0 \
    --max-time-min "${MINUTES:-0}" ${TRAIN_ARGS:-}

# 6. Held-out evaluation of the saved (bf16) weights, and the model directory.
"$PY" tools/train/eval.py --model "$DATA/run/final" --data "$DATA/sft_val" --count 200 --json "$DATA/run/eval.json"
rm -rf "$OUT.new" && cp -r "$DATA/run/final" "$OUT.new"
cp models/default/README.md "$OUT.new/README.md" 2>/dev/null || true
rm -rf "$OUT" && mv "$OUT.new" "$OUT"
du -sh "$OUT"
