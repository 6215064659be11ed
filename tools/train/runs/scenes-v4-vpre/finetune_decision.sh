#!/usr/bin/env bash
# 2026-12-25 (twenty-second session), issue 11, stage 2 again (finetune.sh was stopped at step
# 1,700: at its step-1,600 snapshot the plans agreed with the ground truth's braking in 73.6 %
# of the selection scenes, the L2 worse in every scenario). The stage-1 checkpoint, vision
# frozen, plus two training-only pressures on where the decision is made: the tokens spelling
# x of the 1.0 s and 1.5 s waypoints weighted 5x in the token loss (train.py
# --decision-token-weight; under teacher forcing every later waypoint follows from the ones
# written) and DecisionAux (--decision-aux-weight: plan and braking logit read linearly from
# the position that writes the first target token). Learning rate 2e-4, 45 minutes.
set -euo pipefail
D=${D:-/work/data6}
PY=${PY:-/work/venv-train/bin/python}
MIN=${MIN:-45}
BASE=${BASE:-$D/vpre/base}
OUT=${OUT:-$D/run_vpre_d}
nohup "$PY" tools/train/train.py --base "$BASE" --data "$D/sft_train" --val "$D/sft_val" \
    --eval-count 50 --eval-every 100000 --out "$OUT" --bevvlm-json "$D/cfg/bevvlm.json" \
    --mirror --lateral-weight 2 --oversample stop_obstacle=2,stop_pedestrian=2,follow=2 \
    --aux-weight 0.3 --vision-aux-weight 0.5 --brake-aux-weight 1.0 --freeze-vision \
    --decision-aux-weight 1.0 --decision-token-weight 5 \
    --steps 100000 --max-time-min "$MIN" --batch-size 16 --lr 2e-4 --warmup 30 \
    --save-every 100 --snapshot-every 800 --threads 2 --seed 24 > "$OUT.log" 2>&1 &
