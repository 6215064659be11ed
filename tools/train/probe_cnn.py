#!/usr/bin/env python3
"""Can the braking decision be read from the picture at all? A small CNN (GroupNorm) on the
224-px BEV-HD map plus the ego status, trained from scratch to classify "the ground truth brakes"
(`common.brakes`: covers < 80 % of constant velocity's 3-s distance, from >= 2 m/s), against the
same head on the status alone; held-out agreement per epoch (read it against the share that does
not brake).

  python tools/train/probe_cnn.py N_TRAIN img|status THREADS EPOCHS D/sft_train D/sft_sel88
"""
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).parent))
import common  # noqa: E402
from probe import status_features  # noqa: E402


def load(d, n=0):
    """Images, status features and braking labels of the scenes from >= 2 m/s."""
    items = common.load_export(d)[: n or None]
    imgs = common.load_images_u8([it["image"] for it in items], 224)
    ms = [it["meta"] for it in items]
    g = [common.brakes(m, m["ground_truth"]) for m in ms]
    keep = np.array([x is not None for x in g])
    y = np.array([1.0 if x else 0.0 for x in g], dtype=np.float32)
    return imgs[keep], torch.tensor(status_features(ms)[keep], dtype=torch.float32), torch.tensor(y[keep])


def conv(i, o, stride):
    return torch.nn.Sequential(torch.nn.Conv2d(i, o, 3, stride, 1), torch.nn.GroupNorm(8, o), torch.nn.ReLU())


def prep(u8):
    return (torch.from_numpy(np.ascontiguousarray(u8)).permute(0, 3, 1, 2).float() / 255.0 - 0.5) / 0.25


def main():
    n_train, mode, threads, epochs, train_dir, test_dir = sys.argv[1:7]
    torch.set_num_threads(int(threads))
    torch.manual_seed(0)
    tri, trs, try_ = load(train_dir, int(n_train))
    tei, tes, tey = load(test_dir)
    use_img = mode == "img"
    print(len(tri), "train", len(tei), "test; brake share", try_.mean().item(), tey.mean().item(), flush=True)
    feat = torch.nn.Sequential(conv(3, 16, 2), conv(16, 32, 2), conv(32, 32, 1), conv(32, 64, 2), conv(64, 64, 1),
                               conv(64, 64, 2), torch.nn.AdaptiveAvgPool2d((7, 7)), torch.nn.Flatten())
    head = torch.nn.Sequential(torch.nn.Linear(64 * 49 * use_img + trs.shape[1], 128), torch.nn.ReLU(),
                               torch.nn.Dropout(0.3), torch.nn.Linear(128, 1))
    ps = list(head.parameters()) + (list(feat.parameters()) if use_img else [])
    opt = torch.optim.AdamW(ps, 1e-3, weight_decay=1e-3)

    def f(x, s):
        return head(torch.cat([feat(prep(x)), s], 1) if use_img else s).squeeze(1)

    t0 = time.time()
    for ep in range(int(epochs)):
        perm = torch.randperm(len(tri))
        feat.train()
        head.train()
        for s in range(0, len(tri) - 63, 64):
            idx = perm[s:s + 64]
            loss = torch.nn.functional.binary_cross_entropy_with_logits(f(tri[idx.numpy()], trs[idx]), try_[idx])
            opt.zero_grad()
            loss.backward()
            opt.step()
        feat.eval()
        head.eval()
        with torch.no_grad():
            p = torch.cat([f(tei[i:i + 100], tes[i:i + 100]) for i in range(0, len(tei), 100)])
        print(f"epoch {ep} loss {loss.item():.3f} held-out agreement "
              f"{((p > 0) == (tey > 0.5)).float().mean().item() * 100:.1f} % ({time.time() - t0:.0f} s)", flush=True)


if __name__ == "__main__":
    main()
