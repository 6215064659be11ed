#!/usr/bin/env bash
# The exact commands of the 2026-12-21 continuation of models/default on v2 scenes with the
# picture-only auxiliary regression (issue 11), run from the repo root on a 2-core AMD EPYC
# (AVX2, no AVX-512 / AMX: f32 training). Data lives outside the repository in $D.
set -euo pipefail
D=${D:-/work/data3}
B=${B:-target/release/bevvlm}
PY=${PY:-/work/venv-train/bin/python}
# 1. The previous run's exports are reused ($D/sft_val: seed 777, 200 scenes; $D/sft_train: seed
#    1000, 12,000 scenes; see ../scenes-v2-long/command.sh; rendered with tiny-skia's stroker);
#    8,000 more training scenes from another seed (rendered with the distance-coverage stroker
#    the server now uses). Held-out evaluation seed 99000 is never used here.
"$B" export-sft --synth-count 8000 --seed 2000 --out "$D/sft_train2" --model-config models/default/bevvlm.json \
    --pca-basis models/default/pca_basis.safetensors --jobs 2
# 2. Training: warm start from the shipped model (the 2026-12-20 weights), token loss +
#    0.3 x the waypoint regression from the target positions (as before) + 1.0 x the
#    picture-only regression from the image positions (VisionAux in train.py); cosine over
#    the steps, 2 CPU threads; paused with SIGSTOP while code was built or benchmarked.
nohup "$PY" tools/train/train.py --base models/default --data "$D/sft_train,$D/sft_train2" --val "$D/sft_val" \
    --eval-count 50 --eval-every 1000 --out "$D/run4" --bevvlm-json models/default/bevvlm.json \
    --steps 4500 --max-time-min 170 --batch-size 16 --lr 7e-4 --warmup 50 --aux-weight 0.3 \
    --vision-aux-weight 1.0 --save-every 100 --snapshot-every 400 --threads 2 --seed 2 > "$D/run4.log" 2>&1
# 3. (as run) steps 1-400 ran with --steps 4500; my builds slowed the steps from 1.2 s to 2.5-6 s,
#    so the run was stopped and resumed from its step-400 checkpoint with --steps 3000 (the
#    cosine jumps from 8 % to 12 % of its course):
# nohup "$PY" tools/train/train.py ...the same flags but --steps 3000... --resume > "$D/run4_part2.log" 2>&1 &
# 4. (as run) steps ran at 1.7-1.9 s even when quiet (the machine slowed down during the day), so
#    the run was resumed once more from its step-700 checkpoint with --steps 2600 (cosine from
#    23 % to 27 % of its course), to end inside the session:
# nohup "$PY" tools/train/train.py ...the same flags but --steps 2600... --resume > "$D/run4_part3.log" 2>&1 &
