#!/usr/bin/env python3
"""Can the braking decision be read from the picture at all? A small CNN (GroupNorm) on the
224-px BEV-HD map plus the ego status, trained from scratch to classify "the ground truth brakes"
(covers < 80 % of constant velocity's 3-s distance, from >= 2 m/s), against the same head on the
status alone; held-out agreement per epoch (read it against the share that does not brake).

  python tools/train/probe_cnn.py N_TRAIN img|status THREADS EPOCHS D/sft_train D/sft_sel88
"""
import sys, time, numpy as np, torch
sys.path.insert(0, str(__import__('pathlib').Path(__file__).parent))
import common
from probe import status_features
torch.set_num_threads(int(sys.argv[3]) if len(sys.argv) > 3 else 1); torch.manual_seed(0)
def load(d, n=0):
    items = common.load_export(d)[: n or None]
    imgs = common.load_images_u8([it["image"] for it in items], 224)
    ms = [it["meta"] for it in items]
    v = np.array([max(m["velocity"][0], 0) for m in ms]); dist = np.array([np.hypot(*m["ground_truth"][-1]) for m in ms])
    keep = v >= 2
    y = (dist < 0.8 * 3 * v).astype(np.float32)
    return imgs[keep], torch.tensor(status_features(ms)[keep], dtype=torch.float32), torch.tensor(y[keep])
TRAIN, TEST = sys.argv[5], sys.argv[6]
tri, trs, try_ = load(TRAIN, int(sys.argv[1]))
tei, tes, tey = load(TEST)
use_img = sys.argv[2] == 'img'
print(len(tri), 'train', len(tei), 'test; brake share', try_.mean().item(), tey.mean().item(), flush=True)
c = lambda i, o, st: torch.nn.Sequential(torch.nn.Conv2d(i, o, 3, st, 1), torch.nn.GroupNorm(8, o), torch.nn.ReLU())
feat = torch.nn.Sequential(c(3, 16, 2), c(16, 32, 2), c(32, 32, 1), c(32, 64, 2), c(64, 64, 1), c(64, 64, 2), torch.nn.AdaptiveAvgPool2d((7, 7)), torch.nn.Flatten())
head = torch.nn.Sequential(torch.nn.Linear(64 * 49 * use_img + trs.shape[1], 128), torch.nn.ReLU(), torch.nn.Dropout(0.3), torch.nn.Linear(128, 1))
ps = list(head.parameters()) + (list(feat.parameters()) if use_img else [])
opt = torch.optim.AdamW(ps, 1e-3, weight_decay=1e-3)
prep = lambda u8: (torch.from_numpy(np.ascontiguousarray(u8)).permute(0, 3, 1, 2).float() / 255.0 - 0.5) / 0.25
def f(x, s): return head(torch.cat([feat(prep(x)), s], 1) if use_img else s).squeeze(1)
E = int(sys.argv[4]) if len(sys.argv) > 4 else 6; t0 = time.time()
for ep in range(E):
    perm = torch.randperm(len(tri)); feat.train(); head.train()
    for s in range(0, len(tri) - 63, 64):
        idx = perm[s:s + 64]
        loss = torch.nn.functional.binary_cross_entropy_with_logits(f(tri[idx.numpy()], trs[idx]), try_[idx])
        opt.zero_grad(); loss.backward(); opt.step()
    feat.eval(); head.eval()
    with torch.no_grad(): p = torch.cat([f(tei[i:i + 100], tes[i:i + 100]) for i in range(0, len(tei), 100)])
    print(f"epoch {ep} loss {loss.item():.3f} held-out agreement {((p > 0) == (tey > 0.5)).float().mean().item() * 100:.1f} % ({time.time() - t0:.0f} s)", flush=True)
