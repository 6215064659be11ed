#!/usr/bin/env bash
# 2026-12-25 (twenty-first session), issue 11: the shipped weights' braking decision agrees with
# the ground truth as often as a linear function of the ego status does (76 % of 356 selection
# scenes each; tools/train/probe.py), so the picture does not decide it. This run adds dense
# perception targets at the image positions (train.py --perception-aux-weight, PerceptionAux:
# per 3.1 m cell the vehicle / pedestrian coverage, the agents' speed and which agent is in the
# ego's way, from the vision tower's output and from the language model's image positions),
# otherwise the v4 run's recipe (../scenes-v4-shipped), from the shipped weights.
# Data: the v4 scenes of ../scenes-v4/export.sh exported again with this export-sft, whose
# meta.jsonl carries the agents' boxes (the images and train.jsonl are byte-identical):
#   B=target/release/bevvlm; D=/work/data6; mkdir -p $D/cfg
#   cp models/default/bevvlm.json models/default/pca_basis.safetensors $D/cfg/
#   $B export-sft --synth-count 8000 --seed 1000 --out $D/sft_train --model-config $D/cfg/bevvlm.json --pca-basis $D/cfg/pca_basis.safetensors --jobs 2
#   $B export-sft --synth-count 200 --seed 777 --out $D/sft_val --model-config $D/cfg/bevvlm.json --pca-basis $D/cfg/pca_basis.safetensors --jobs 2
set -euo pipefail
D=${D:-/work/data6}
PY=${PY:-/work/venv-train/bin/python}
MIN=${MIN:-65}
OUT=${OUT:-$D/run}
nohup "$PY" tools/train/train.py --base models/default --data "$D/sft_train" --val "$D/sft_val" \
    --eval-count 50 --eval-every 100000 --out "$OUT" --bevvlm-json "$D/cfg/bevvlm.json" \
    --mirror --lateral-weight 2 --oversample stop_obstacle=2,stop_pedestrian=2,follow=2 \
    --aux-weight 0.3 --vision-aux-weight 0.5 --perception-aux-weight 0.5 \
    --steps 100000 --max-time-min "$MIN" --batch-size 16 --lr 1.5e-4 --warmup 30 \
    --save-every 100 --snapshot-every 800 --threads 2 --seed 22 > "$OUT.log" 2>&1 &
