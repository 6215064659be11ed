#!/usr/bin/env python3
"""Trains a Qwen2.5-VL-architecture BEV-VLM planner on an `export-sft` directory.

From scratch (the shipped models/default; CPU is enough):

    .venv/bin/python tools/train/train.py --data /work/data/sft_train --val /work/data/sft_val \
        --tokenizer tools/train/tokenizer.json --bevvlm-json models/default/bevvlm.json \
        --out /work/data/run --steps 3000 --batch-size 16 --lr 1e-3 --threads 2

Fine-tuning a real checkpoint (e.g. Qwen/Qwen2.5-VL-3B-Instruct downloaded to a local dir) on a
GPU, full or LoRA (`pip install -r tools/train/requirements-gpu.txt` for peft):

    python tools/train/train.py --base /models/Qwen2.5-VL-3B-Instruct --device cuda --bf16 \
        --data sft_train --val sft_val --bevvlm-json bevvlm.json --out run3b \
        --steps 4000 --batch-size 8 --lr 2e-5 --warmup 100 --freeze-vision [--lora] \
        [--gradient-checkpointing]

What it does:
* every example is the Rust planner's exact input: the model's chat template with one image and
  the export's prompt, `<|image_pad|>` expanded to (S/28)^2 tokens; the target is the export's
  assistant text followed by `<|im_end|>`; the loss covers only those target tokens;
* images are the export's PNGs (rendered by the serving code); pixel values are computed like
  `Qwen2VLImageProcessor` (checked against it at start-up) from a uint8 cache held in memory;
* AdamW (no weight decay on norms, biases and embeddings), linear warm-up then cosine decay to
  `--min-lr-ratio`, gradient clipping, fixed seeds; the loss is logged every `--log-every`
  steps to stdout and `<out>/log.jsonl`; a greedy-decoding evaluation on `--val` (parse rate,
  L2 against the ground truth and the constant-velocity baseline) runs every `--eval-every`
  steps; a resumable checkpoint (`<out>/checkpoint/`: model, optimiser, step) is written
  every `--save-every` steps, and `<out>/final/` is a complete model directory at the end.
"""

import argparse
import json
import re
import math
import os
import random
import shutil
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
import common  # noqa: E402

from transformers import (  # noqa: E402
    Qwen2_5_VLConfig,
    Qwen2_5_VLForConditionalGeneration,
    Qwen2_5_VLProcessor,
    Qwen2TokenizerFast,
    Qwen2VLImageProcessor,
)

# The official Qwen2.5-VL-Instruct chat template (as tools/qwen/make_fixtures.py).
CHAT_TEMPLATE = (
    "{% set image_count = namespace(value=0) %}{% set video_count = namespace(value=0) %}"
    "{% for message in messages %}{% if loop.first and message['role'] != 'system' %}"
    "<|im_start|>system\nYou are a helpful assistant.<|im_end|>\n{% endif %}"
    "<|im_start|>{{ message['role'] }}\n{% if message['content'] is string %}"
    "{{ message['content'] }}<|im_end|>\n{% else %}{% for content in message['content'] %}"
    "{% if content['type'] == 'image' or 'image' in content or 'image_url' in content %}"
    "{% set image_count.value = image_count.value + 1 %}{% if add_vision_id %}Picture "
    "{{ image_count.value }}: {% endif %}<|vision_start|><|image_pad|><|vision_end|>"
    "{% elif content['type'] == 'video' or 'video' in content %}"
    "{% set video_count.value = video_count.value + 1 %}{% if add_vision_id %}Video "
    "{{ video_count.value }}: {% endif %}<|vision_start|><|video_pad|><|vision_end|>"
    "{% elif 'text' in content %}{{ content['text'] }}{% endif %}{% endfor %}<|im_end|>\n"
    "{% endif %}{% endfor %}{% if add_generation_prompt %}<|im_start|>assistant\n{% endif %}"
)


def parse_args():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", required=True, help="export-sft output directory (training); several, comma-separated, are concatenated")
    ap.add_argument("--val", help="export-sft directory for the periodic greedy evaluation")
    ap.add_argument("--out", required=True, help="run directory (log, checkpoints, final model)")
    ap.add_argument("--tokenizer", default="tools/train/tokenizer.json",
                    help="tokenizer.json for a from-scratch model (build_tokenizer.py)")
    ap.add_argument("--bevvlm-json", required=True,
                    help="the model's bevvlm.json (copied into the model dir with its PCA basis)")
    ap.add_argument("--base", help="fine-tune this Qwen2.5-VL checkpoint dir instead of training from scratch")
    ap.add_argument("--lora", action="store_true", help="with --base: LoRA on the language model (peft)")
    ap.add_argument("--lora-r", type=int, default=16)
    ap.add_argument("--lora-alpha", type=int, default=32)
    ap.add_argument("--freeze-vision", action="store_true", help="do not train the vision tower")
    ap.add_argument("--gradient-checkpointing", action="store_true")
    # From-scratch architecture.
    ap.add_argument("--text-hidden", type=int, default=256)
    ap.add_argument("--text-layers", type=int, default=4)
    ap.add_argument("--text-heads", type=int, default=4)
    ap.add_argument("--text-kv-heads", type=int, default=2)
    ap.add_argument("--text-intermediate", type=int, default=704)
    ap.add_argument("--vision-hidden", type=int, default=128)
    ap.add_argument("--vision-depth", type=int, default=4)
    ap.add_argument("--vision-heads", type=int, default=4)
    ap.add_argument("--vision-intermediate", type=int, default=512)
    ap.add_argument("--fullatt", default="1,3", help="vision full-attention block indexes")
    # Optimisation.
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--batch-size", type=int, default=16)
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--min-lr-ratio", type=float, default=0.05)
    ap.add_argument("--warmup", type=int, default=100)
    ap.add_argument("--weight-decay", type=float, default=0.05)
    ap.add_argument("--grad-clip", type=float, default=1.0)
    ap.add_argument("--aux-weight", type=float, default=0.0,
                    help="weight of the auxiliary waypoint regression (0 = off), see AuxHead")
    ap.add_argument("--vision-aux-weight", type=float, default=0.0,
                    help="weight of the picture-only waypoint regression (0 = off), see VisionAux")
    ap.add_argument("--perception-aux-weight", type=float, default=0.0,
                    help="weight of the dense perception targets at the image positions (0 = off), "
                         "see PerceptionAux; needs meta.jsonl with agents")
    ap.add_argument("--brake-aux-weight", type=float, default=0.0,
                    help="weight of the picture-only braking decision (0 = off), see BrakeAux")
    ap.add_argument("--decision-aux-weight", type=float, default=0.0,
                    help="weight of a training-only plan + braking regression from the position that writes "
                         "the first target token (DecisionAux)")
    ap.add_argument("--decision-token-weight", type=float, default=1.0,
                    help="token-loss weight of the tokens spelling x of the 1.0 s and 1.5 s waypoints "
                         "(decision_mask)")
    ap.add_argument("--oversample", default="",
                    help="scenario=K,... : each epoch holds the listed scenarios' examples K times "
                         "(integer K >= 1), e.g. curve=2,lane_change=2 for the ones the model plans "
                         "worse than the baselines; scenario@LO-HI=K only those with a prompt speed "
                         "in [LO, HI) m/s")
    ap.add_argument("--mirror", action="store_true",
                    help="mirror augmentation: every batch holds half its scenes and the same scenes "
                         "mirrored left-right (image rows flipped, y of the waypoints and the yaw "
                         "rate negated, turn left <-> turn right), so the side of a lateral "
                         "manoeuvre can only come from the picture")
    ap.add_argument("--lateral-weight", type=float, default=1.0,
                    help="token-loss weight of the y-value tokens of examples with a lateral "
                         "manoeuvre (|y| of the last waypoint >= 0.5 m); 1 = plain token loss")
    ap.add_argument("--aux-state", default=None,
                    help="a run's checkpoint/state.pt whose trained AuxHead / VisionAux weights "
                         "initialise the auxiliary heads of a --base run (they are not in the model dir)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--bf16", action="store_true", help="bf16 autocast (CPU with AMX, or CUDA)")
    ap.add_argument("--device", default="cpu", help="cpu, cuda, cuda:N")
    ap.add_argument("--threads", type=int, default=2, help="torch CPU threads")
    ap.add_argument("--no-compile", action="store_true",
                    help="do not torch.compile the decoder layers and vision blocks")
    ap.add_argument("--limit", type=int, default=0, help="use only the first N training examples")
    ap.add_argument("--log-every", type=int, default=10)
    ap.add_argument("--eval-every", type=int, default=0, help="0: only at the end")
    ap.add_argument("--eval-count", type=int, default=50)
    ap.add_argument("--save-every", type=int, default=250)
    ap.add_argument("--snapshot-every", type=int, default=0,
                    help="also write a complete model directory to <out>/latest every N steps "
                         "(0: never), so a stopped run leaves a servable model")
    ap.add_argument("--max-time-min", type=float, default=0,
                    help="stop (and save) after this many minutes even if --steps is not reached")
    ap.add_argument("--resume", action="store_true", help="continue from <out>/checkpoint")
    ap.add_argument("--save-dtype", default="bfloat16", choices=["bfloat16", "float32"],
                    help="dtype of the final model.safetensors")
    ap.add_argument("--model-id", default=None, help="override bevvlm.json's model_id in the final dir")
    return ap.parse_args()


def seed_all(seed: int):
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


def make_tokenizer(path: str) -> Qwen2TokenizerFast:
    ids = json.loads(Path(path + ".ids.json").read_text())
    tok = Qwen2TokenizerFast(
        tokenizer_file=path,
        eos_token="<|im_end|>",
        pad_token="<|endoftext|>",
        additional_special_tokens=ids["special_tokens"],
        model_max_length=32768,
    )
    tok.chat_template = CHAT_TEMPLATE
    return tok, ids


def make_processor(image_processor, tokenizer) -> Qwen2_5_VLProcessor:
    try:
        from transformers import Qwen2VLVideoProcessor

        video_processor = Qwen2VLVideoProcessor()
    except Exception:  # needs torchvision; videos are not used
        video_processor = None
    return Qwen2_5_VLProcessor(image_processor=image_processor, tokenizer=tokenizer,
                               video_processor=video_processor, chat_template=CHAT_TEMPLATE)


def make_image_processor(size: int) -> Qwen2VLImageProcessor:
    # min/max_pixels bracket size x size, so BEV images (multiples of 28) are never resized.
    return Qwen2VLImageProcessor(
        min_pixels=56 * 56,
        max_pixels=max(28 * 28 * 1280, size * size),
        patch_size=14,
        temporal_patch_size=2,
        merge_size=2,
        image_mean=common.IMAGE_MEAN,
        image_std=common.IMAGE_STD,
    )


def scratch_config(args, ids) -> Qwen2_5_VLConfig:
    head_dim = args.text_hidden // args.text_heads
    half = head_dim // 2
    # Qwen's [16, 24, 24] of 64, scaled: t gets 1/4, h and w 3/8 each.
    t = half // 4
    h = (half - t) // 2
    mrope = [t, h, half - t - h]
    text = dict(
        vocab_size=ids["vocab_size"],
        hidden_size=args.text_hidden,
        intermediate_size=args.text_intermediate,
        num_hidden_layers=args.text_layers,
        num_attention_heads=args.text_heads,
        num_key_value_heads=args.text_kv_heads,
        hidden_act="silu",
        max_position_embeddings=4096,
        rms_norm_eps=1e-6,
        rope_theta=1000000.0,
        rope_scaling={"type": "mrope", "mrope_section": mrope},
        tie_word_embeddings=True,
        initializer_range=0.02,
        use_sliding_window=False,
        bos_token_id=ids["bos_token_id"],
        eos_token_id=ids["eos_token_id"],
        pad_token_id=ids["pad_token_id"],
    )
    vision = dict(
        depth=args.vision_depth,
        hidden_size=args.vision_hidden,
        hidden_act="silu",
        intermediate_size=args.vision_intermediate,
        num_heads=args.vision_heads,
        in_channels=3,
        patch_size=14,
        spatial_merge_size=2,
        temporal_patch_size=2,
        window_size=112,
        out_hidden_size=args.text_hidden,
        fullatt_block_indexes=[int(x) for x in args.fullatt.split(",") if x != ""],
        initializer_range=0.02,
    )
    return Qwen2_5_VLConfig(
        text_config=text,
        vision_config=vision,
        image_token_id=ids["image_token_id"],
        video_token_id=ids["video_token_id"],
        vision_start_token_id=ids["vision_start_token_id"],
        vision_end_token_id=ids["vision_end_token_id"],
        vision_token_id=ids["vision_token_id"],
        **text,
    )


def _fmt(v: float) -> str:
    """Two decimals, never "-0.00" (as the Rust formatter)."""
    t = f"{v:.2f}"
    return t[1:] if t in ("-0.00",) else t


def mirror_item(it):
    """The example mirrored left-right: y of the waypoints and the yaw rate negated, turn
    left <-> turn right (the image rows are flipped in `Examples.get`)."""
    import re
    swap = {"turn left": "turn right", "turn right": "turn left"}
    m = dict(it["meta"]) if it["meta"] is not None else None
    prompt = re.sub(r"yaw rate (-?\d+\.\d+) rad/s",
                    lambda g: f"yaw rate {_fmt(-float(g.group(1)))} rad/s", it["prompt"])
    prompt = re.sub(r"command: (turn left|turn right)", lambda g: f"command: {swap[g.group(1)]}", prompt)
    pts = common.parse_waypoints(it["target"])
    target = "[" + ",".join(f"({_fmt(x)},{_fmt(-y)})" for x, y in pts) + "]"
    if m is not None:
        m["ground_truth"] = [[x, -y] for x, y in m["ground_truth"]]
        m["velocity"] = [m["velocity"][0], -m["velocity"][1]]
        m["acceleration"] = [m["acceleration"][0], -m["acceleration"][1]]
        m["yaw_rate"] = -m["yaw_rate"]
        m["command"] = swap.get(m["command"], m["command"])
    return dict(it, prompt=prompt, target=target, meta=m, scene_id=it["scene_id"] + "-mirrored")


def _value_mask(tokenizer, target: str, group: int, waypoints):
    """Per target token (as `Examples` tokenises it, eos last): whether it spells part of the x
    (group 1) or y (group 2) value of the waypoints `waypoints` (0-based)."""
    import re
    enc = tokenizer(target, add_special_tokens=False, return_offsets_mapping=True)
    spans = [m.span(group) for k, m in enumerate(re.finditer(r"\((-?\d+\.\d+),(-?\d+\.\d+)\)", target))
             if k in waypoints]
    return [any(a < e and b > s0 for s0, e in spans) for a, b in enc["offset_mapping"]] + [False]


def decision_mask(tokenizer, target: str, waypoints=(1, 2)):
    """Per target token (as `Examples` tokenises it, eos last): whether it spells part of the x
    value of waypoints `waypoints` (0-based; default the 1.0 s and 1.5 s ones). Under teacher
    forcing the braking decision is visible in the target only from there on: at 0.5 s the
    braking and the non-braking ground truths differ from constant velocity by 0.07 and -0.05 m
    (medians), at 1.0 s by 0.66 and -0.18 m, and every later waypoint is predictable from the
    ones already written. So these few tokens are where the token loss asks the model to read
    the cause from the picture."""
    return _value_mask(tokenizer, target, 1, waypoints)


def lateral_mask(tokenizer, target: str):
    """Per target token (as `Examples` tokenises it, eos last): whether it spells part of a y
    value of a target with a lateral manoeuvre (|y6| >= 0.5 m); all False otherwise."""
    pts = common.parse_waypoints(target)
    lateral = pts is not None and abs(pts[-1][1]) >= 0.5
    return _value_mask(tokenizer, target, 2, range(common.NUM_WAYPOINTS) if lateral else ())


class Examples:
    """Tokenised examples and their images (uint8, in memory)."""

    def __init__(self, dir_, tokenizer, image_size, eos_id, limit=0, mirror=False, lateral=False,
                 perception=False, decision=False):
        t0 = time.time()
        # Several exports may be given, comma-separated (e.g. a split extended with a new seed).
        self.items = [it for d in str(dir_).split(",") for it in common.load_export(d)]
        if limit:
            self.items = self.items[:limit]
        n_img = common.image_tokens(image_size)
        self.prompt = [common.prompt_ids(tokenizer, it["prompt"], n_img) for it in self.items]
        self.target = [tokenizer(it["target"], add_special_tokens=False)["input_ids"] + [eos_id]
                       for it in self.items]
        self.images = common.load_images_u8([it["image"] for it in self.items], image_size)
        self.image_size = image_size
        # Mirrored twins (index i + len(self)), only for --mirror; per-token lateral masks only
        # for --lateral-weight.
        self.items_m = [mirror_item(it) for it in self.items] if mirror else []
        self.prompt_m = [common.prompt_ids(tokenizer, it["prompt"], n_img) for it in self.items_m]
        self.target_m = [tokenizer(it["target"], add_special_tokens=False)["input_ids"] + [eos_id]
                         for it in self.items_m]
        self.lateral = ([lateral_mask(tokenizer, it["target"]) for it in self.items + self.items_m]
                        if lateral else None)
        self.decision = ([decision_mask(tokenizer, it["target"]) for it in self.items + self.items_m]
                         if decision else None)
        # Dense perception targets (--perception-aux-weight); a mirror's are its rows flipped.
        self.perception = None
        if perception:
            assert all(it["meta"] is not None and "agents" in it["meta"] for it in self.items), \
                f"{dir_}: meta.jsonl has no agents (export again with this version of export-sft)"
            self.perception = np.stack([perception_targets(it["meta"], image_size) for it in self.items])
        lens = [len(p) + len(t) for p, t in zip(self.prompt + self.prompt_m, self.target + self.target_m)]
        # Batches are padded to one length (static shapes for torch.compile).
        self.max_len = max(lens)
        print(f"{dir_}: {len(self.items)} examples, sequence length {min(lens)}..{max(lens)} "
              f"(target {min(map(len, self.target))}..{max(map(len, self.target))}), "
              f"loaded in {time.time() - t0:.1f} s", flush=True)

    def __len__(self):
        return len(self.items)

    def get(self, i):
        """(prompt ids, target ids, item, image) of example `i`; `i >= len(self)` is the mirror
        of `i - len(self)`."""
        n = len(self.items)
        if i < n:
            return self.prompt[i], self.target[i], self.items[i], self.images[i]
        j = i - n
        return self.prompt_m[j], self.target_m[j], self.items_m[j], self.images[j][::-1]

    def meta(self, i):
        return self.get(i)[2]["meta"]

    def perception_batch(self, idx):
        n = len(self.items)
        return torch.from_numpy(np.ascontiguousarray(
            np.stack([self.perception[i] if i < n else self.perception[i - n][::-1] for i in idx])))

    def prompt_batch(self, idx, pad_id):
        """The prompts of examples `idx` (no targets), left-padded so that each ends at the last
        position: input_ids, attention_mask, pixel_values, image_grid_thw."""
        L = max(len(self.prompt[i]) for i in idx)
        input_ids = torch.full((len(idx), L), pad_id, dtype=torch.long)
        mask = torch.zeros((len(idx), L), dtype=torch.long)
        for r, i in enumerate(idx):
            p = self.prompt[i]
            input_ids[r, L - len(p):] = torch.tensor(p)
            mask[r, L - len(p):] = 1
        pix = common.patchify(torch.from_numpy(self.images[idx]))
        grid = torch.tensor([common.grid_thw(self.image_size)] * len(idx), dtype=torch.long)
        return input_ids, mask, pix, grid

    def batch(self, idx, pad_id, lateral_weight=1.0, decision_weight=1.0):
        got = [self.get(i) for i in idx]
        seqs = [p + t for p, t, _, _ in got]
        n = max(self.max_len, max(map(len, seqs)))
        input_ids = torch.full((len(idx), n), pad_id, dtype=torch.long)
        labels = torch.full((len(idx), n), -100, dtype=torch.long)
        mask = torch.zeros((len(idx), n), dtype=torch.long)
        for r, i in enumerate(idx):
            s = seqs[r]
            input_ids[r, : len(s)] = torch.tensor(s)
            mask[r, : len(s)] = 1
            p = len(got[r][0])
            labels[r, p: len(s)] = torch.tensor(got[r][1])
        imgs = np.ascontiguousarray(np.stack([g[3] for g in got]))
        pix = common.patchify(torch.from_numpy(imgs))
        grid = torch.tensor([common.grid_thw(self.image_size)] * len(idx), dtype=torch.long)
        out = dict(input_ids=input_ids, attention_mask=mask, labels=labels,
                   pixel_values=pix, image_grid_thw=grid)
        if lateral_weight != 1.0 or decision_weight != 1.0:
            w = torch.ones((len(idx), n), dtype=torch.float32)
            for r, i in enumerate(idx):
                p = len(got[r][0])
                for masks, weight in ((self.lateral, lateral_weight), (self.decision, decision_weight)):
                    if weight != 1.0:
                        sel = torch.tensor(masks[i], dtype=torch.bool)
                        w[r, p: p + len(sel)][sel] = weight
            out["token_weights"] = w
        return out


def weighted_token_loss(logits, labels, weights):
    """Cross-entropy of the target tokens, each weighted (`weights`, aligned with `labels`),
    normalised by the total weight."""
    lg = logits[:, :-1].float()
    lb = labels[:, 1:]
    w = weights[:, 1:].to(lg.device)
    ce = torch.nn.functional.cross_entropy(lg.reshape(-1, lg.shape[-1]), lb.reshape(-1),
                                           ignore_index=-100, reduction="none").view(lb.shape)
    m = (lb != -100).float() * w
    return (ce * m).sum() / m.sum()


class AuxHead(torch.nn.Module):
    """Training-only auxiliary loss (not part of the saved model): a linear regression from the
    final hidden state at every position that predicts a target token to the twelve ground-truth
    numbers (x scaled by 1/20, y by 1/5). Its dense, smooth gradient teaches the network early to
    gather speed, acceleration, yaw rate, command and the map into the positions that write the
    waypoint digits, which the token loss alone learns only after a long plateau."""

    SCALE = (20.0, 5.0)

    def __init__(self, hidden: int):
        super().__init__()
        self.proj = torch.nn.Linear(hidden, 2 * common.NUM_WAYPOINTS)
        torch.nn.init.zeros_(self.proj.weight)
        torch.nn.init.zeros_(self.proj.bias)

    def loss(self, hidden, labels, gt):
        # hidden[:, i] predicts labels[:, i + 1]
        pos = labels[:, 1:] != -100
        h = hidden[:, :-1][pos]  # [n, H]
        rows = torch.nonzero(pos)[:, 0]
        y = gt[rows]  # [n, 12]
        return torch.nn.functional.mse_loss(self.proj(h.float()), y)

    @classmethod
    def targets(cls, metas):
        out = []
        for m in metas:
            g = m["ground_truth"]
            out.append([v / cls.SCALE[j] for p in g for j, v in enumerate(p)])
        return torch.tensor(out, dtype=torch.float32)


class VisionAux(torch.nn.Module):
    """Training-only auxiliary loss (not part of the saved model) that makes the picture carry
    the plan: a small regression from the final hidden states at the *image* positions, plus the
    ego status the prompt gives (speed, acceleration, yaw rate, command), to the twelve
    ground-truth numbers. The image tokens come before the prompt's text, so under causal
    attention those states see the picture and nothing of the prompt: the only way to lower this
    loss is to encode the road's shape, the blocked lane and the obstacles ahead *at the image
    positions*, where the positions that write the waypoints can read them. The token loss alone
    found a plan from speed and command first (prompt only 1.02x the full input's L2)."""

    COMMANDS = ("go straight", "turn left", "turn right")

    def __init__(self, hidden: int, n_image_tokens: int, per_token: int = 16, width: int = 256):
        super().__init__()
        self.per_token = torch.nn.Linear(hidden, per_token)
        self.mlp = torch.nn.Sequential(
            torch.nn.Linear(n_image_tokens * per_token + 3 + len(self.COMMANDS), width),
            torch.nn.GELU(),
            torch.nn.Linear(width, 2 * common.NUM_WAYPOINTS),
        )
        torch.nn.init.zeros_(self.mlp[2].weight)
        torch.nn.init.zeros_(self.mlp[2].bias)

    @classmethod
    def status(cls, metas):
        rows = []
        for m in metas:
            cmd = [1.0 if m["command"] == c else 0.0 for c in cls.COMMANDS]
            rows.append([m["velocity"][0] / 20.0, m["acceleration"][0] / 3.0, m["yaw_rate"] * 10.0] + cmd)
        return torch.tensor(rows, dtype=torch.float32)

    def loss(self, hidden, input_ids, image_token_id, status, gt):
        b = hidden.shape[0]
        h = hidden[input_ids == image_token_id].reshape(b, -1, hidden.shape[-1])  # [B, n_img, H]
        f = self.per_token(h.float()).flatten(1)
        return torch.nn.functional.mse_loss(self.mlp(torch.cat([f, status], dim=1)), gt)


def perception_targets(meta, image_size: int, extent_m: float = 50.0, cells_per_patch: int = 2):
    """Dense training-only targets of one scene on a grid of cells (`cells_per_patch` per 14-px
    patch side, so 3.1 m at 224 px over +-50 m), from the record's agent boxes (`meta["agents"]`,
    EGO frame, t = 0.5 .. 3 s; t = 0 extrapolated linearly from the first two):
      0 vehicle  share of the cell covered by a vehicle box at t = 0
      1 walker   the same for pedestrians
      2 motion   the covering agent's forward speed / 5 m/s at t = 0 (clamped -3..3; the BEV's
                 agent-motion plane), 0 where nothing covers the cell
      3 in way   the share covered by an agent that is *in the ego's way*: one of its boxes
                 (t = 0 .. 3 s) comes within its half width + 1.3 m of the ego's path (the
                 ground-truth waypoints, extended straight along their last heading to 60 m),
                 or a walker walking across within 12 m of it (> 0.5 m/s sideways), its t = 0
                 centre ahead of the ego's front: the stopped car, the lead, the pedestrian at
                 the crossing; not the car in the next lane, the one behind, or the lane-change
                 blocker the plan steers around
    Boxes cover at least 1.5 m x 1.5 m (a walker would fall between the sample points).
    Returns float32 [G, G, 4], rows top to bottom as the image's (row 0 = +y, the ego's left)."""
    n = image_size // 14 * cells_per_patch
    px = image_size / n
    # Three by three sample points per cell, at pixel centres in metres.
    off = (np.arange(3) + 0.5) / 3.0
    idx = (np.arange(n)[:, None] + off[None, :]).reshape(-1) * px  # pixel coordinate
    coord = idx / image_size * 2 * extent_m - extent_m  # metres from the image's left / top edge
    xs = coord  # columns: x forward
    ys = -coord  # rows: y left is up
    X, Y = np.meshgrid(xs, ys)  # [3n, 3n]
    agents = meta.get("agents") or []
    if not agents:
        return np.zeros((n, n, 4), dtype=np.float32)
    # The ego's path ahead: (0, 0), the waypoints, then straight on along the last heading.
    path = np.array([[0.0, 0.0]] + [list(p) for p in meta["ground_truth"]], dtype=np.float64)
    head = np.array([1.0, 0.0])
    for k in range(len(path) - 1, 0, -1):
        d = path[k] - path[k - 1]
        if np.hypot(*d) > 0.3:
            head = d / np.hypot(*d)
            break
    ext = max(0.0, 60.0 - float(np.hypot(*np.diff(path, axis=0).T).sum()))
    path = np.concatenate([path, path[-1] + head * np.linspace(1.0, ext, max(2, int(ext)))[:, None]])
    dense = [path[0]]
    for a, b in zip(path[:-1], path[1:]):
        k = max(1, int(np.hypot(*(b - a)) / 0.5))
        dense += [a + (b - a) * t for t in np.linspace(1.0 / k, 1.0, k)]
    dense = np.array(dense)
    cov = np.zeros((4,) + X.shape, dtype=np.float32)
    for a in agents:
        bx = np.array(a["boxes"], dtype=np.float64)  # [6, 5]
        if len(bx) == 0:
            continue
        b0 = bx[0].copy()
        if len(bx) > 1:
            b0[:2] = 2 * bx[0, :2] - bx[1, :2]
            v = (bx[1, :2] - bx[0, :2]) / 0.5
        else:
            v = np.zeros(2)
        x0, y0, yaw, ln, wd = b0
        # Small walkers would fall between the sample points: cover at least 1.5 m x 1.5 m.
        ln, wd = max(ln, 1.5), max(wd, 1.5)
        c, s = np.cos(yaw), np.sin(yaw)
        dx, dy = X - x0, Y - y0
        inside = (np.abs(dx * c + dy * s) <= ln / 2) & (np.abs(-dx * s + dy * c) <= wd / 2)
        if not inside.any():
            continue
        walker = a["kind"] == "pedestrian"
        cov[1 if walker else 0][inside] = 1.0
        cov[2][inside] = np.clip(v[0] / 5.0, -3.0, 3.0)
        centres = np.concatenate([b0[None, :2], bx[:, :2]])
        d = np.hypot(centres[:, None, 0] - dense[None, :, 0], centres[:, None, 1] - dense[None, :, 1])
        j = d.argmin(1)
        near = d[np.arange(len(centres)), j] <= b0[4] / 2 + 1.3
        # A walker crossing the road ahead (walking across it, within 12 m of the path) counts
        # before it reaches the path: the ego yields to it at the crossing.
        crossing = walker and abs(v[1]) > 0.5 and d.min() <= 12.0
        # Ahead of the ego's front at t = 0 (a car following the ego is not in its way).
        if x0 > 2.0 and (crossing or np.any(near & (j > 0))):
            cov[3][inside] = 1.0
    # Mean over each cell's 3 x 3 points.
    return np.ascontiguousarray(cov.reshape(4, n, 3, n, 3).mean((2, 4)).transpose(1, 2, 0))


class PerceptionAux(torch.nn.Module):
    """Training-only dense perception targets (not part of the saved model; `perception_targets`):
    per image token, the vehicle / pedestrian coverage, agent speed and 'in the ego's way' of
    each of its cells, predicted linearly from (a) the vision tower's output (the merged tokens
    the language model reads) and (b) the language model's last hidden states at the image
    positions (which see the picture and nothing of the prompt). A linear head per token cannot
    memorise a scene the way `VisionAux`'s flattening MLP can: the features themselves must say
    where the agents are, how fast they go and which of them is on the ego's path. Measured before
    this head (`tools/train/probe.py`): the shipped weights' braking decision agreed with the
    ground truth no more often than a linear function of the ego status (76 %)."""

    def __init__(self, hidden: int, cells_per_token: int = 4):
        super().__init__()
        self.k = cells_per_token  # cells per token side
        # Each on the features normalised (their scale differs between the two places), from
        # zero: the model starts where its weights are.
        self.vis = torch.nn.Sequential(torch.nn.LayerNorm(hidden, elementwise_affine=False),
                                       torch.nn.Linear(hidden, self.k * self.k * 3))
        self.lm = torch.nn.Sequential(torch.nn.LayerNorm(hidden, elementwise_affine=False),
                                      torch.nn.Linear(hidden, self.k * self.k * 4))
        for head in (self.vis, self.lm):
            torch.nn.init.zeros_(head[1].weight)
            torch.nn.init.zeros_(head[1].bias)

    def _tokens(self, t):
        """[B, G, G, C] cell targets -> [B, n_tokens, k * k * C] in token order (row-major)."""
        b, g, _, c = t.shape
        m = g // self.k
        return t.reshape(b, m, self.k, m, self.k, c).permute(0, 1, 3, 2, 4, 5).reshape(b, m * m, -1)

    def _one(self, pred, tgt, ch):
        """pred, tgt [B, T, k*k, ch]: BCE on the coverages (positives weighted 5x: they are
        sparse), MSE on the speed where something covers the cell."""
        cov = [i for i in range(ch) if i != 2]
        bce = torch.nn.functional.binary_cross_entropy_with_logits(
            pred[..., cov], tgt[..., cov], pos_weight=torch.full((len(cov),), 5.0, device=pred.device))
        occ = (tgt[..., 0] + tgt[..., 1]).clamp(max=1.0)
        mse = ((pred[..., 2] - tgt[..., 2]) ** 2 * occ).sum() / occ.sum().clamp(min=1.0)
        return bce + mse

    def token_targets(self, targets):
        """[B, G, G, 4] cell targets -> [B, n_tokens, k * k, 4]."""
        t = self._tokens(targets)
        return t.reshape(t.shape[0], t.shape[1], self.k * self.k, 4)

    def predict(self, head, hidden, input_ids, image_token_id):
        """[B, n_tokens, k * k, C] logits (speed: the value) of `head` (self.vis or self.lm)."""
        b = input_ids.shape[0]
        h = hidden[input_ids == image_token_id].reshape(b, -1, hidden.shape[-1]).float()
        return head(h).reshape(b, h.shape[1], self.k * self.k, -1)

    def loss(self, hidden0, hidden_last, input_ids, image_token_id, targets):
        t = self.token_targets(targets)
        pv = self.predict(self.vis, hidden0, input_ids, image_token_id)
        pl = self.predict(self.lm, hidden_last, input_ids, image_token_id)
        return self._one(pv, t[..., :3], 3) + self._one(pl, t, 4)


class BrakeAux(torch.nn.Module):
    """Training-only braking decision from the picture (not part of the saved model): from the
    language model's last hidden states at the image positions (the picture, nothing of the
    prompt), each token through one small linear map, pooled by mean and max over the tokens,
    then with the ego status through a linear layer to one logit: does the ground truth brake
    (cover < 80 % of constant velocity's 3-s distance, from >= 2 m/s at t = 0). The pooling keeps
    the head too small to memorise scenes (`VisionAux`'s flattening MLP fits its training scenes
    to 0.05 and its features do not carry the decision held out; tools/train/probe.py), so the
    tokens themselves must say whether something ahead makes the ego brake."""

    def __init__(self, hidden: int, per_token: int = 32):
        super().__init__()
        self.per_token = torch.nn.Sequential(torch.nn.LayerNorm(hidden, elementwise_affine=False),
                                             torch.nn.Linear(hidden, per_token), torch.nn.GELU())
        self.out = torch.nn.Linear(2 * per_token + 3 + len(VisionAux.COMMANDS), 1)

    @staticmethod
    def labels(metas):
        """(label, mask) per example: 1 where the ground truth brakes; mask 0 below 2 m/s."""
        g = [common.brakes(meta, meta["ground_truth"]) for meta in metas]
        return (torch.tensor([1.0 if x else 0.0 for x in g]),
                torch.tensor([0.0 if x is None else 1.0 for x in g]))

    @staticmethod
    def masked_bce(logits, metas):
        """Mean BCE of braking logits against `labels`, over the examples from >= 2 m/s."""
        y, m = (t.to(logits.device) for t in BrakeAux.labels(metas))
        bce = torch.nn.functional.binary_cross_entropy_with_logits(logits, y, reduction="none")
        return (bce * m).sum() / m.sum().clamp(min=1.0)

    def logits(self, hidden, input_ids, image_token_id, status):
        """[B] braking logits from the hidden states at the image positions and the status."""
        b = hidden.shape[0]
        h = self.per_token(hidden[input_ids == image_token_id].reshape(b, -1, hidden.shape[-1]).float())
        return self.out(torch.cat([h.mean(1), h.amax(1), status], dim=1)).squeeze(1)

    def loss(self, hidden, input_ids, image_token_id, status, metas):
        return self.masked_bce(self.logits(hidden, input_ids, image_token_id, status), metas)


class DecisionAux(torch.nn.Module):
    """Training-only (not saved): the plan and the braking decision read linearly from the last
    hidden state at the position that writes the first target token, i.e. before any waypoint
    is written. `AuxHead` reads every target position, where the waypoints already written give
    the later ones away (`decision_mask`); this one asks the decision to be formed where the
    generation starts: MSE to the twelve ground-truth numbers (AuxHead scaling) plus BCE of a
    braking logit (`common.brakes`, masked below 2 m/s)."""

    def __init__(self, hidden: int):
        super().__init__()
        self.norm = torch.nn.LayerNorm(hidden, elementwise_affine=False)
        self.proj = torch.nn.Linear(hidden, 1 + 2 * common.NUM_WAYPOINTS)
        torch.nn.init.zeros_(self.proj.weight)
        torch.nn.init.zeros_(self.proj.bias)

    def predict(self, hidden, labels):
        """[B, 13]: the braking logit, then the twelve scaled numbers."""
        first = (labels != -100).float().argmax(dim=1) - 1  # the position predicting the first target token
        h = hidden[torch.arange(hidden.shape[0], device=hidden.device), first]
        return self.proj(self.norm(h.float()))

    def loss(self, hidden, labels, gt, metas):
        o = self.predict(hidden, labels)
        return torch.nn.functional.mse_loss(o[:, 1:], gt) + BrakeAux.masked_bce(o[:, 0], metas)


def check_against_processor(ex: Examples, tokenizer, image_processor):
    """The fast path (uint8 cache + patchify, manual template expansion) must give what the
    transformers processor gives."""
    from PIL import Image

    proc = make_processor(image_processor, tokenizer)
    it = ex.items[0]
    img = Image.open(it["image"]).convert("RGB")
    text = common.chat_prompt(tokenizer, it["prompt"])
    ref = proc(text=[text], images=[img], return_tensors="pt")
    assert ref["input_ids"][0].tolist() == ex.prompt[0], "prompt tokenisation differs from the processor"
    mine = common.patchify(torch.from_numpy(ex.images[:1]))
    d = (mine - ref["pixel_values"]).abs().max().item()
    assert d < 1e-5, f"pixel values differ from Qwen2VLImageProcessor by {d}"
    assert ref["image_grid_thw"][0].tolist() == common.grid_thw(ex.image_size)
    # Joint tokenisation of prompt + target equals the concatenation (what generation sees).
    joint = tokenizer(proc.tokenizer.decode(ex.prompt[0]) + it["target"], add_special_tokens=True)["input_ids"]
    assert joint == ex.prompt[0] + ex.target[0][:-1], "target tokens depend on the prompt boundary"


SPEED_RE = re.compile(r"Speed (-?[0-9.]+) m/s")


def epoch_pool(ex: "Examples", spec: str) -> np.ndarray:
    """The example indices one epoch draws from: every example once, the scenarios named in
    `spec` ("curve=2,lane_change=3") K times; `name@LO-HI=K` only the examples whose prompt
    speed is in [LO, HI) m/s (e.g. `straight@9-18=2`: the free-road speeds at which stop scenes
    also occur). An example matching several parts takes the largest K."""
    parts = []
    for part in filter(None, (p.strip() for p in spec.split(","))):
        name, k = part.split("=")
        band = None
        if "@" in name:
            name, rng = name.split("@")
            lo, hi = (float(v) for v in rng.split("-"))
            band = (lo, hi)
        if int(k) < 1:
            raise SystemExit(f"--oversample {part}: K must be >= 1")
        parts.append((name, band, int(k)))
    known = {it.get("scenario") for it in ex.items}
    for name, _, _ in parts:
        if name not in known:
            raise SystemExit(f"--oversample: no training example has scenario {name!r} (have {sorted(known)})")

    def mult(it):
        m = 1
        for name, band, k in parts:
            if it.get("scenario") != name:
                continue
            if band is not None:
                sp = SPEED_RE.search(it["prompt"])
                if sp is None or not band[0] <= float(sp.group(1)) < band[1]:
                    continue
            m = max(m, k)
        return m

    idx = [i for i, it in enumerate(ex.items) for _ in range(mult(it))]
    return np.asarray(idx, dtype=np.int64)


def lr_at(step, args, elapsed_min=0.0):
    """Linear warm-up, then cosine decay over the run; with --max-time-min the run's progress
    is the larger of the step and the time fractions, so a time-limited run still ends at the
    minimum learning rate."""
    if step < args.warmup:
        return args.lr * (step + 1) / args.warmup
    p = min(1.0, (step - args.warmup) / max(1, args.steps - args.warmup))
    if args.max_time_min:
        p = max(p, min(1.0, elapsed_min / args.max_time_min))
    return args.lr * (args.min_lr_ratio + (1 - args.min_lr_ratio) * 0.5 * (1 + math.cos(math.pi * p)))


def param_groups(model, wd):
    decay, no_decay = [], []
    for n, p in model.named_parameters():
        if not p.requires_grad:
            continue
        if p.ndim < 2 or "norm" in n or "ln_q" in n or "embed_tokens" in n:
            no_decay.append(p)
        else:
            decay.append(p)
    return [{"params": decay, "weight_decay": wd}, {"params": no_decay, "weight_decay": 0.0}]


@torch.no_grad()
def greedy_eval(model, ex: Examples, tokenizer, device, count, max_new_tokens, eos_ids, batch=25,
                autocast=None):
    """Greedy decoding on the first `count` examples (left-padded batches): parse rate, L2 of the
    model (unparseable outputs fall back to constant velocity, as the server falls back) and of
    the constant-velocity baseline, ST-P3 and UniAD conventions."""
    model.eval()
    n = min(count, len(ex))
    pad = tokenizer.pad_token_id
    texts, preds, gts, cvs, ok = [], [], [], [], 0
    per_scenario = {}
    for s in range(0, n, batch):
        idx = list(range(s, min(n, s + batch)))
        input_ids, mask, pix, grid = ex.prompt_batch(idx, pad)
        L = input_ids.shape[1]
        ctx = torch.autocast(device.type, dtype=torch.bfloat16) if autocast else _null()
        # Generation has changing shapes: run the compiled blocks eagerly.
        with ctx, torch.compiler.set_stance("force_eager"):
            out = model.generate(input_ids=input_ids.to(device), attention_mask=mask.to(device),
                                 pixel_values=pix.to(device), image_grid_thw=grid.to(device),
                                 max_new_tokens=max_new_tokens, do_sample=False,
                                 eos_token_id=eos_ids, pad_token_id=pad)
        for r, i in enumerate(idx):
            gen = out[r, L:].tolist()
            text = tokenizer.decode(gen, skip_special_tokens=True)
            texts.append(text)
            m = ex.items[i]["meta"]
            gt = m["ground_truth"]
            cv = common.cv_baseline(m)
            p = common.parse_waypoints(text)
            if p is not None:
                ok += 1
            pred = p if p is not None else cv
            preds.append(pred)
            gts.append(gt)
            cvs.append(cv)
            sc = ex.items[i]["scenario"]
            per_scenario.setdefault(sc, [[], [], []])
            per_scenario[sc][0].append(pred)
            per_scenario[sc][1].append(gt)
            per_scenario[sc][2].append(cv)
    model.train()
    res = {
        "count": n,
        "parsed": ok,
        "model": common.l2_metrics(preds, gts),
        "cv": common.l2_metrics(cvs, gts),
        "per_scenario": {k: {"model_stp3_avg": common.l2_metrics(v[0], v[1])["stp3_avg"],
                             "cv_stp3_avg": common.l2_metrics(v[2], v[1])["stp3_avg"], "n": len(v[0])}
                         for k, v in sorted(per_scenario.items())},
        "examples": [{"scene_id": ex.items[i]["scene_id"], "target": ex.items[i]["target"],
                      "generated": texts[i]} for i in range(min(3, n))],
    }
    res["ratio_stp3_avg"] = res["model"]["stp3_avg"] / max(1e-9, res["cv"]["stp3_avg"])
    return res


class _null:
    def __enter__(self):
        return None

    def __exit__(self, *a):
        return False


def save_model_dir(model, tokenizer, image_processor, ids, args, out: Path, extra_card=None):
    """A complete model directory: HF files, bevvlm.json and its PCA basis."""
    if out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True)
    m = model
    if hasattr(m, "merge_and_unload"):
        m = m.merge_and_unload()
    gc = m.generation_config
    gc.eos_token_id = ids["eos_token_ids"]
    gc.pad_token_id = ids["pad_token_id"]
    gc.bos_token_id = ids["bos_token_id"]
    gc.do_sample = False
    gc.temperature = None
    gc.top_p = None
    gc.top_k = None
    dtype = torch.bfloat16 if args.save_dtype == "bfloat16" else torch.float32
    orig = next(m.parameters()).dtype
    m.to(dtype)
    m.config.dtype = dtype
    m.save_pretrained(out, safe_serialization=True)
    m.to(orig)
    proc = make_processor(image_processor, tokenizer)
    proc.save_pretrained(out)
    # tokenizer.json is enough for the fast tokenizer and the Rust loader.
    for f in ["vocab.json", "merges.txt"]:
        (out / f).unlink(missing_ok=True)
    # The chat template also in tokenizer_config.json (older loaders read it there).
    tc_path = out / "tokenizer_config.json"
    tc = json.loads(tc_path.read_text())
    tc["chat_template"] = CHAT_TEMPLATE
    tc_path.write_text(json.dumps(tc, indent=2, ensure_ascii=False) + "\n")
    if not (out / "chat_template.json").exists():
        (out / "chat_template.json").write_text(json.dumps({"chat_template": CHAT_TEMPLATE}, indent=2) + "\n")
    bj = json.loads(Path(args.bevvlm_json).read_text())
    if args.model_id:
        bj["model_id"] = args.model_id
    if bj.get("pca_basis"):
        src = Path(args.bevvlm_json).parent / bj["pca_basis"]
        shutil.copy(src, out / Path(bj["pca_basis"]).name)
        bj["pca_basis"] = Path(bj["pca_basis"]).name
    (out / "bevvlm.json").write_text(json.dumps(bj, indent=2) + "\n")
    if extra_card:
        (out / "train_summary.json").write_text(json.dumps(extra_card, indent=2) + "\n")


def main():
    args = parse_args()
    torch.set_num_threads(args.threads)
    seed_all(args.seed)
    device = torch.device(args.device)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    bj = json.loads(Path(args.bevvlm_json).read_text())
    image_size = bj.get("image_size", 448)
    max_new = bj.get("max_new_tokens", 96)

    if args.base:
        proc = Qwen2_5_VLProcessor.from_pretrained(args.base)
        tokenizer = proc.tokenizer
        image_processor = make_image_processor(image_size)
        cfg_json = json.loads((Path(args.base) / "config.json").read_text())
        eos = tokenizer.convert_tokens_to_ids("<|im_end|>")
        ids = {
            "vocab_size": cfg_json.get("vocab_size"),
            "pad_token_id": tokenizer.convert_tokens_to_ids("<|endoftext|>"),
            "bos_token_id": tokenizer.convert_tokens_to_ids("<|endoftext|>"),
            "eos_token_id": eos,
            "eos_token_ids": [eos, tokenizer.convert_tokens_to_ids("<|endoftext|>")],
        }
        if tokenizer.chat_template is None:
            tokenizer.chat_template = CHAT_TEMPLATE
        model = Qwen2_5_VLForConditionalGeneration.from_pretrained(
            # f32 master weights for full fine-tuning (bf16 autocast does the compute); LoRA keeps
            # the frozen base in bf16.
            args.base, dtype=torch.bfloat16 if (args.bf16 and args.lora) else torch.float32,
            attn_implementation="sdpa")
    else:
        tokenizer, ids = make_tokenizer(args.tokenizer)
        image_processor = make_image_processor(image_size)
        cfg = scratch_config(args, ids)
        model = Qwen2_5_VLForConditionalGeneration._from_config(cfg, attn_implementation="sdpa")
    if args.freeze_vision:
        for n, p in model.named_parameters():
            if "visual" in n:
                p.requires_grad_(False)
    if args.lora:
        from peft import LoraConfig, get_peft_model

        lcfg = LoraConfig(r=args.lora_r, lora_alpha=args.lora_alpha, lora_dropout=0.05,
                          target_modules=r".*language_model.*\.(q_proj|k_proj|v_proj|o_proj|gate_proj|up_proj|down_proj)")
        model = get_peft_model(model, lcfg)
        model.print_trainable_parameters()
    if args.gradient_checkpointing:
        model.gradient_checkpointing_enable()
    model.to(device)
    n_params = sum(p.numel() for p in model.parameters())
    n_vis = sum(p.numel() for n, p in model.named_parameters() if "visual" in n)
    print(f"model: {n_params / 1e6:.2f} M parameters ({n_vis / 1e6:.2f} M vision), "
          f"{sum(p.numel() for p in model.parameters() if p.requires_grad) / 1e6:.2f} M trainable", flush=True)

    train = Examples(args.data, tokenizer, image_size, ids["eos_token_id"], args.limit,
                     mirror=args.mirror, lateral=args.lateral_weight != 1.0,
                     perception=args.perception_aux_weight > 0, decision=args.decision_token_weight != 1.0)
    check_against_processor(train, tokenizer, image_processor)
    # Speed-ups that compute the same function: batched window attention, compiled blocks.
    probe = {k: v.to(device) for k, v in train.batch(list(range(min(args.batch_size, len(train)))), ids["pad_token_id"]).items()}
    with torch.no_grad():
        ref_loss = model(**probe).loss.item()
    common.install_fast_vision_attention()
    if not args.no_compile:
        common.compile_blocks(model)
    with torch.no_grad():
        fast_loss = model(**probe).loss.item()
    assert abs(fast_loss - ref_loss) < 1e-4 * max(1.0, abs(ref_loss)), (ref_loss, fast_loss)
    print(f"fast path check: loss {ref_loss:.6f} (reference) vs {fast_loss:.6f}", flush=True)
    val = Examples(args.val, tokenizer, image_size, ids["eos_token_id"], args.eval_count) if args.val else None

    hidden = model.config.get_text_config().hidden_size
    # The training-only heads: checkpoint key, loss weight, log key, constructor. Those switched
    # on get parameter groups after the model's in this order (the order they were added to the
    # project), so a checkpoint written before a later head was switched on still resumes: the
    # optimizer fallback below keeps the old groups' state by position.
    head_specs = [
        ("aux", args.aux_weight, "aux_loss", lambda: AuxHead(hidden)),
        ("vaux", args.vision_aux_weight, "vision_aux_loss", lambda: VisionAux(hidden, common.image_tokens(image_size))),
        ("paux", args.perception_aux_weight, "perception_aux_loss", lambda: PerceptionAux(hidden)),
        ("baux", args.brake_aux_weight, "brake_aux_loss", lambda: BrakeAux(hidden)),
        ("daux", args.decision_aux_weight, "decision_aux_loss", lambda: DecisionAux(hidden)),
    ]
    heads = {key: make().to(device) for key, w, _, make in head_specs if w > 0}
    weights = {key: w for key, w, _, _ in head_specs}
    groups = param_groups(model, args.weight_decay)
    groups += [{"params": list(h.parameters()), "weight_decay": 0.0} for h in heads.values()]
    opt = torch.optim.AdamW(groups, lr=args.lr, betas=(0.9, 0.98), eps=1e-8)

    def load_heads(st, source=None):
        for key, head in heads.items():
            if st.get(key) is not None:
                head.load_state_dict(st[key])
                if source:
                    print(f"{key} head initialised from {source}", flush=True)

    if args.aux_state:
        load_heads(torch.load(args.aux_state, map_location="cpu", weights_only=False), args.aux_state)
    start = 0
    ck = out / "checkpoint"
    if args.resume and (ck / "state.pt").exists():
        st = torch.load(ck / "state.pt", map_location="cpu", weights_only=False)
        model.load_state_dict(st["model"])
        load_heads(st)
        try:
            opt.load_state_dict(st["opt"])
        except ValueError:
            # The parameter groups changed (e.g. the auxiliary head was switched on): keep the
            # model's moments, start the new group fresh.
            o = st["opt"]
            n_old = len(o["param_groups"])
            cur = opt.state_dict()
            cur["state"] = {k: v for k, v in o["state"].items()}
            for i in range(n_old):
                cur["param_groups"][i].update({k: v for k, v in o["param_groups"][i].items() if k != "params"})
            opt.load_state_dict(cur)
            print("optimizer state restored for the model's parameter groups only", flush=True)
        start = st["step"]
        random.setstate(st["py_rng"])
        torch.set_rng_state(st["torch_rng"])
        print(f"resumed at step {start}", flush=True)

    rng = np.random.default_rng(args.seed)
    pool = epoch_pool(train, args.oversample)
    if len(pool) != len(train):
        print(f"oversampling {args.oversample}: {len(pool)} examples per epoch", flush=True)

    def shuffled():
        return pool[rng.permutation(len(pool))]

    order, pos, epoch = shuffled(), 0, 0
    # Skip what a resumed run already consumed.
    # Scenes drawn per step (with --mirror each comes with its mirror image).
    draw = args.batch_size // 2 if args.mirror else args.batch_size
    for _ in range(start):
        if pos + draw > len(order):
            order, pos, epoch = shuffled(), 0, epoch + 1
        pos += draw

    log = open(out / "log.jsonl", "a")
    meta = {"args": vars(args), "params": n_params, "vision_params": n_vis, "train_examples": len(train),
            "torch": torch.__version__}
    (out / "run.json").write_text(json.dumps(meta, indent=2) + "\n")
    model.train()
    t_start = time.time()
    acc_loss, acc_n, t_log = 0.0, 0, time.time()
    acc_heads = dict.fromkeys(heads, 0.0)
    last_eval = None
    step = start
    autocast = args.bf16
    while step < args.steps:
        if pos + draw > len(order):
            order, pos, epoch = shuffled(), 0, epoch + 1
        idx = order[pos: pos + draw]
        pos += draw
        if args.mirror:
            # Half the batch's scenes, each beside its mirror image.
            idx = list(idx) + [i + len(train) for i in idx]
        b = {k: v.to(device) for k, v in train.batch(idx, ids["pad_token_id"], args.lateral_weight,
                                                                args.decision_token_weight).items()}
        tw = b.pop("token_weights", None)
        head_loss = {}
        lr = lr_at(step, args, (time.time() - t_start) / 60)
        for g in opt.param_groups:
            g["lr"] = lr
        ctx = torch.autocast(device.type, dtype=torch.bfloat16) if autocast else _null()
        with ctx:
            if not heads and tw is None:
                loss = lm_loss = model(**b).loss
            else:
                o = model(**b, output_hidden_states=True)
                metas = [train.meta(i) for i in idx]
                gt = AuxHead.targets(metas).to(device)
                status = VisionAux.status(metas).to(device)
                first, last, img = o.hidden_states[0], o.hidden_states[-1], model.config.image_token_id
                lm_loss = o.loss if tw is None else weighted_token_loss(o.logits, b["labels"], tw)
                if "aux" in heads:
                    head_loss["aux"] = heads["aux"].loss(last, b["labels"], gt)
                if "vaux" in heads:
                    head_loss["vaux"] = heads["vaux"].loss(last, b["input_ids"], img, status, gt)
                if "paux" in heads:
                    head_loss["paux"] = heads["paux"].loss(first, last, b["input_ids"], img,
                                                           train.perception_batch(idx).to(device))
                if "baux" in heads:
                    head_loss["baux"] = heads["baux"].loss(last, b["input_ids"], img, status, metas)
                if "daux" in heads:
                    head_loss["daux"] = heads["daux"].loss(last, b["labels"], gt, metas)
                loss = lm_loss
                for key, hl in head_loss.items():
                    loss = loss + weights[key] * hl
        opt.zero_grad(set_to_none=True)
        loss.backward()
        gn = torch.nn.utils.clip_grad_norm_(model.parameters(), args.grad_clip)
        opt.step()
        step += 1
        acc_loss += lm_loss.item()
        for key, hl in head_loss.items():
            acc_heads[key] += hl.item()
        acc_n += 1
        if step % args.log_every == 0 or step == args.steps:
            dt = time.time() - t_log
            rec = {"step": step, "epoch": epoch, "loss": acc_loss / acc_n, "lr": lr}
            rec |= {log_key: acc_heads[key] / acc_n if key in heads else None for key, _, log_key, _ in head_specs}
            rec |= {"grad_norm": float(gn), "s_per_step": dt / acc_n, "elapsed_min": (time.time() - t_start) / 60}
            print(json.dumps(rec), flush=True)
            log.write(json.dumps(rec) + "\n")
            log.flush()
            acc_loss, acc_n, t_log = 0.0, 0, time.time()
            acc_heads = dict.fromkeys(heads, 0.0)
        timeout = args.max_time_min and (time.time() - t_start) / 60 >= args.max_time_min
        if val is not None and args.eval_every and step % args.eval_every == 0 and step != args.steps:
            te = time.time()
            last_eval = greedy_eval(model, val, tokenizer, device, args.eval_count, max_new,
                                    ids["eos_token_ids"], autocast=autocast)
            last_eval["step"] = step
            print("eval " + json.dumps({k: last_eval[k] for k in ["step", "parsed", "count", "ratio_stp3_avg"]}
                                       | {"model_stp3_avg": last_eval["model"]["stp3_avg"],
                                          "cv_stp3_avg": last_eval["cv"]["stp3_avg"],
                                          "eval_s": round(time.time() - te, 1)}), flush=True)
            log.write(json.dumps({"eval": last_eval}) + "\n")
            log.flush()
            t_log += time.time() - te
        if step % args.save_every == 0 or step == args.steps or timeout:
            ck.mkdir(exist_ok=True)
            tmp = ck / "state.pt.tmp"
            torch.save({"model": model.state_dict(), "opt": opt.state_dict(), "step": step,
                        **{key: heads[key].state_dict() if key in heads else None for key, *_ in head_specs},
                        "py_rng": random.getstate(), "torch_rng": torch.get_rng_state()}, tmp)
            os.replace(tmp, ck / "state.pt")
        if args.snapshot_every and step % args.snapshot_every == 0 and step != args.steps:
            save_model_dir(model, tokenizer, image_processor, ids, args, out / "latest",
                           {"steps": step, "wall_s": time.time() - t_start, "params": n_params,
                            "train_examples": len(train), "batch_size": args.batch_size,
                            "snapshot": True})
        if timeout:
            print(f"stopping at step {step}: --max-time-min reached", flush=True)
            break
    wall = time.time() - t_start
    final_eval = None
    if val is not None:
        final_eval = greedy_eval(model, val, tokenizer, device, args.eval_count, max_new,
                                 ids["eos_token_ids"], autocast=autocast)
        final_eval["step"] = step
        log.write(json.dumps({"eval": final_eval}) + "\n")
        print("final eval " + json.dumps(final_eval), flush=True)
    summary = {"steps": step, "wall_s": wall, "params": n_params, "train_examples": len(train),
               "batch_size": args.batch_size, "final_eval": final_eval}
    save_model_dir(model, tokenizer, image_processor, ids, args, out / "final", summary)
    print(f"done: {step} steps in {wall / 60:.1f} min -> {out / 'final'}", flush=True)


if __name__ == "__main__":
    main()
