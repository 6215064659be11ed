#!/usr/bin/env python3
"""Stage 1 of a two-stage recipe for issue 11: train the vision tower (and its merger) *alone*
to carry the braking decision, then fine-tune the whole VLM from it (train.py --base on the
directory this writes).

Why: the shipped weights' braking decision agrees with the ground truth as often as never
braking (75.8 vs 76.1 %, tools/train/braking.py) while a small CNN trained on the same pictures
reaches 80-81 % after 3-5 passes (probe_cnn.py); heads on the whole VLM got 1-3 passes in their
budgets and stayed at the base rate. A step of the vision tower alone costs a fraction of a VLM
step, so it gets many passes in the same minutes.

Head (training-only, not saved): per merged token LayerNorm -> linear -> + a learned embedding
of the token's grid position (the tower's 2-D RoPE is relative, so the head is told where each
token lies relative to the ego at the centre) -> GELU, pooled by mean and max over the tokens,
with the ego status (VisionAux.status) through a small MLP to a braking logit (BCE, masked below
2 m/s, `common.brakes`) and the twelve ground-truth numbers (AuxHead scaling, MSE). Half of
each batch is mirrored left-right (image rows flipped, y / yaw rate / turn commands swapped).

  python tools/train/pretrain_vision.py --base models/default --data D/sft_train \
      --val D/sft_sel88 --out D/vpre --minutes 30

Writes OUT/log.jsonl (per-epoch held-out scores), OUT/head.pt and OUT/base/ (the base
checkpoint with the trained vision tower, f32, ready for train.py --base).
"""
import argparse
import json
import math
import shutil
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).parent))
import common  # noqa: E402
from heads_eval import auc  # noqa: E402
from probe import brake_accuracy, plans  # noqa: E402
from train import AuxHead, BrakeAux, VisionAux, mirror_item  # noqa: E402
from transformers import Qwen2_5_VLForConditionalGeneration  # noqa: E402


class PooledHead(torch.nn.Module):
    def __init__(self, hidden: int, n_tokens: int, per_token: int = 64, width: int = 128):
        super().__init__()
        self.norm = torch.nn.LayerNorm(hidden, elementwise_affine=False)
        self.proj = torch.nn.Linear(hidden, per_token)
        self.pos = torch.nn.Parameter(torch.zeros(n_tokens, per_token))
        self.mlp = torch.nn.Sequential(
            torch.nn.Linear(2 * per_token + 3 + len(VisionAux.COMMANDS), width), torch.nn.GELU(),
            torch.nn.Linear(width, 1 + 2 * common.NUM_WAYPOINTS))

    def forward(self, tokens, status):
        """tokens [B, n, H] (merger output), status [B, 6] -> (brake logit [B], plan [B, 12])."""
        h = torch.nn.functional.gelu(self.proj(self.norm(tokens)) + self.pos)
        o = self.mlp(torch.cat([h.mean(1), h.amax(1), status], dim=1))
        return o[:, 0], o[:, 1:]


def targets(metas):
    """(the twelve scaled numbers, the status) of a batch."""
    return AuxHead.targets(metas), VisionAux.status(metas)


class Data:
    def __init__(self, d, size):
        self.items = common.load_export(d)
        self.images = common.load_images_u8([it["image"] for it in self.items], size)
        self.metas = [it["meta"] for it in self.items]
        self.metas_m = [mirror_item(it)["meta"] for it in self.items]
        self.size = size

    def batch(self, idx, mirror):
        imgs = np.stack([self.images[i][::-1] if f else self.images[i] for i, f in zip(idx, mirror)])
        metas = [self.metas_m[i] if f else self.metas[i] for i, f in zip(idx, mirror)]
        pix = common.patchify(torch.from_numpy(np.ascontiguousarray(imgs)))
        grid = torch.tensor([common.grid_thw(self.size)] * len(idx), dtype=torch.long)
        return pix, grid, metas


def tokens(visual, pix, grid, b):
    out = visual(pix, grid_thw=grid)
    out = getattr(out, "pooler_output", out)  # newer transformers return a model output
    return out.reshape(b, -1, out.shape[-1])


@torch.no_grad()
def evaluate(visual, head, data, batch=50):
    visual.eval()
    head.eval()
    logits, outs = [], []
    for s in range(0, len(data.items), batch):
        idx = list(range(s, min(len(data.items), s + batch)))
        pix, grid, metas = data.batch(idx, [False] * len(idx))
        lg, pl = head(tokens(visual, pix, grid, len(idx)), VisionAux.status(metas))
        logits.append(lg)
        outs.append(pl)
    visual.train()
    head.train()
    lg = torch.cat(logits)
    pl = torch.cat(outs).numpy()
    y, m = BrakeAux.labels(data.metas)
    keep = m > 0
    acc = ((lg > 0) == (y > 0.5))[keep].float().mean().item()
    pred = plans(pl)
    l2 = common.l2_metrics(pred, [mm["ground_truth"] for mm in data.metas])["stp3_avg"]
    return dict(brake_acc=acc, brake_auc=auc(y[keep].numpy(), lg[keep].numpy()),
                never_brake=1 - y[keep].mean().item(), plan_l2=l2,
                plan_brake_acc=float(brake_accuracy(pred, data.metas)[0]), n=int(keep.sum()))


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--base", required=True)
    ap.add_argument("--data", required=True)
    ap.add_argument("--val", required=True, help="selection split (never the held-out seed)")
    ap.add_argument("--out", required=True)
    ap.add_argument("--image-size", type=int, default=224)
    ap.add_argument("--minutes", type=float, default=30)
    ap.add_argument("--batch-size", type=int, default=32)
    ap.add_argument("--lr", type=float, default=5e-4)
    ap.add_argument("--head-lr", type=float, default=1e-3)
    ap.add_argument("--warmup", type=int, default=100)
    ap.add_argument("--plan-weight", type=float, default=1.0)
    ap.add_argument("--eval-every", type=int, default=250)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    rng = np.random.default_rng(args.seed)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)

    model = Qwen2_5_VLForConditionalGeneration.from_pretrained(args.base, dtype=torch.float32,
                                                               attn_implementation="sdpa")
    visual = model.model.visual
    common.install_fast_vision_attention()
    for blk in visual.blocks:
        blk.compile()
    train, val = Data(args.data, args.image_size), Data(args.val, args.image_size)
    hidden = model.config.get_text_config().hidden_size
    head = PooledHead(hidden, common.image_tokens(args.image_size))
    opt = torch.optim.AdamW([{"params": list(visual.parameters()), "lr": args.lr, "weight_decay": 0.05},
                             {"params": list(head.parameters()), "lr": args.head_lr, "weight_decay": 1e-3}],
                            betas=(0.9, 0.98))
    base_lrs = [g["lr"] for g in opt.param_groups]
    log = open(out / "log.jsonl", "w")

    def record(step, extra):
        r = dict(step=step, minutes=round((time.time() - t0) / 60, 2), **extra)
        print(json.dumps(r), flush=True)
        log.write(json.dumps(r) + "\n")
        log.flush()

    t0 = time.time()
    record(0, evaluate(visual, head, val))
    step, order, pos, acc = 0, rng.permutation(len(train.items)), 0, []
    t_last = time.time()
    while True:
        el = (time.time() - t0) / 60
        if el >= args.minutes:
            break
        if pos + args.batch_size > len(order):
            order, pos = rng.permutation(len(train.items)), 0
        idx = order[pos:pos + args.batch_size].tolist()
        pos += args.batch_size
        mirror = (rng.random(len(idx)) < 0.5).tolist()
        pix, grid, metas = train.batch(idx, mirror)
        gt, st = targets(metas)
        # Warmup, then cosine over the time budget.
        f = min(1.0, (step + 1) / args.warmup) * (0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * min(1.0, el / args.minutes))))
        for g, lr in zip(opt.param_groups, base_lrs):
            g["lr"] = lr * f
        lg, pl = head(tokens(visual, pix, grid, len(idx)), st)
        bce = BrakeAux.masked_bce(lg, metas)
        mse = torch.nn.functional.mse_loss(pl, gt)
        loss = bce + args.plan_weight * mse
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(list(visual.parameters()) + list(head.parameters()), 1.0)
        opt.step()
        step += 1
        acc.append((bce.item(), mse.item()))
        if step % args.eval_every == 0:
            a = np.mean(acc, axis=0)
            acc = []
            record(step, dict(train_bce=float(a[0]), train_mse=float(a[1]),
                              s_per_step=round((time.time() - t_last) / args.eval_every, 3),
                              epoch=round(step * args.batch_size / len(train.items), 2),
                              **evaluate(visual, head, val)))
            torch.save({"visual": visual.state_dict(), "head": head.state_dict()}, out / "head.pt")
            t_last = time.time()
    record(step, dict(final=True, epoch=round(step * args.batch_size / len(train.items), 2),
                      **evaluate(visual, head, val)))
    torch.save({"visual": visual.state_dict(), "head": head.state_dict()}, out / "head.pt")
    # The base checkpoint with this vision tower (f32), for train.py --base.
    base = out / "base"
    if base.exists():
        shutil.rmtree(base)
    shutil.copytree(args.base, base)
    (base / "model.safetensors").unlink()
    model.save_pretrained(base, safe_serialization=True)
    print(f"wrote {base}", flush=True)


if __name__ == "__main__":
    main()
