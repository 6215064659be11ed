#!/usr/bin/env python3
"""Builds the tiny random-weight Qwen2.5-VL parity fixtures for tests/qwen_parity.rs.

Reference stack: tools/qwen/requirements.txt (transformers 4.57.6, torch CPU, float32,
attn_implementation="eager"). Run from the repository root:

    .venv/bin/python tools/qwen/make_fixtures.py [--out tests/fixtures/qwen]

What it writes (all small, < 3 MB together):

* `tied/`   - checkpoint A: tied LM head, single `model.safetensors` with the official tensor
  names (`model.*`, `visual.*`), config.json as transformers 4.57 saves it (layout b: flat fields +
  duplicate text_config, rope_scaling.type "default"), chat template in `chat_template.jinja`.
* `untied/` - checkpoint B: untied LM head, sharded safetensors + model.safetensors.index.json,
  tensor names in the transformers >= 4.52 in-memory layout (`model.language_model.*`,
  `model.visual.*`, `lm_head.*`), config.json in the official 4.49 layout (a: flat,
  rope_scaling.type "mrope"), chat template in the legacy `chat_template.json`.
* `cases/<name>/` - one reference case per (checkpoint, image): `image.png`, `ref.safetensors`
  (pixel values (possibly row-subsampled), vision tower output, 3-D position ids, prefill logits at
  selected positions, decode logits at selected steps, greedy tokens) and `case.json`.
* `configs/` - the 3B-Instruct config.json in the three layouts (a, b, c) for the loader test.

Weights: normal(0, 0.1) for every matrix, RMSNorm weights uniform(0.5, 1.5), biases normal(0,
0.1): with transformers' defaults (0.02, ones, zeros) real bugs hide under 1e-3.
"""

import argparse
import copy
import json
import os
import shutil
from pathlib import Path

import numpy as np
import torch
from PIL import Image, ImageDraw
from safetensors.torch import load_file, save_file

import transformers
from transformers import (
    Qwen2_5_VLConfig,
    Qwen2_5_VLForConditionalGeneration,
    Qwen2_5_VLProcessor,
    Qwen2TokenizerFast,
    Qwen2VLImageProcessor,
)

assert transformers.__version__ == "4.57.6", transformers.__version__

# Token ids: the Qwen special tokens, moved inside the tiny vocabulary.
BPE_VOCAB = 990
VOCAB = 1024
SPECIALS = [
    ("<|endoftext|>", 990),
    ("<|im_start|>", 991),
    ("<|im_end|>", 992),
    ("<|object_ref_start|>", 993),
    ("<|object_ref_end|>", 994),
    ("<|box_start|>", 995),
    ("<|box_end|>", 996),
    ("<|quad_start|>", 997),
    ("<|vision_start|>", 998),
    ("<|vision_end|>", 999),
    ("<|image_pad|>", 1000),
    ("<|video_pad|>", 1001),
]
IMAGE_ID, VIDEO_ID, VSTART_ID, VEND_ID = 1000, 1001, 998, 999
EOS_IDS = [992, 990]

# The official Qwen2.5-VL-Instruct chat template (chat_template.json of the Hub repos).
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

CORPUS = [
    "You are a helpful assistant.",
    "Plan the ego trajectory for the next three seconds.",
    "Output six waypoints as [(x, y), ...] in meters, x forward, y left.",
    "[(1.25, -0.50), (2.50, -1.00), (3.75, -1.50), (5.00, -2.00), (6.25, -2.50), (7.50, -3.00)]",
    "The vehicle drives at 12.5 m/s on a straight road with lane markings and a crosswalk.",
    "turn left, turn right, go straight, stop, yield, speed, lane, road, car, map, bev",
    "0 1 2 3 4 5 6 7 8 9 10 11 12 13 14 15 16 17 18 19 20 25 30 40 50 0.5 1.0 1.5 2.0 2.5 3.0",
    "waypoints: (0.0, 0.0) (-1.2, 3.4) [ ] ( ) , . - ego frame, meters",
    "What is in the picture? Describe the scene and the trajectory.",
]


def build_tokenizer(path: Path) -> None:
    """Byte-level BPE over a small corpus, the Qwen special tokens at fixed ids."""
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers, trainers

    tok = Tokenizer(models.BPE())
    tok.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False, use_regex=True)
    tok.decoder = decoders.ByteLevel()
    trainer = trainers.BpeTrainer(
        vocab_size=BPE_VOCAB,
        initial_alphabet=pre_tokenizers.ByteLevel.alphabet(),
        show_progress=False,
        special_tokens=[],
    )
    tok.train_from_iterator(CORPUS * 4, trainer=trainer)
    data = json.loads(tok.to_str())
    vocab = data["model"]["vocab"]
    assert max(vocab.values()) < BPE_VOCAB, max(vocab.values())
    for text, i in SPECIALS:
        vocab[text] = i
    # Fill the unused ids (the trainer stops early on a small corpus, and the model's vocab is
    # 1024) with plain filler tokens, so that every id the model can emit decodes.
    used = set(vocab.values())
    for i in range(VOCAB):
        if i not in used:
            vocab[f"~t{i}~"] = i
    assert sorted(vocab.values()) == list(range(VOCAB))
    data["added_tokens"] = [
        {
            "id": i,
            "content": text,
            "single_word": False,
            "lstrip": False,
            "rstrip": False,
            "normalized": False,
            "special": True,
        }
        for text, i in SPECIALS
    ]
    path.write_text(json.dumps(data, ensure_ascii=False))
    check = Tokenizer.from_file(str(path))
    for text, i in SPECIALS:
        assert check.token_to_id(text) == i, text


def make_processor(tok_dir: Path) -> Qwen2_5_VLProcessor:
    tokenizer = Qwen2TokenizerFast(
        tokenizer_file=str(tok_dir / "tokenizer.json"),
        eos_token="<|im_end|>",
        pad_token="<|endoftext|>",
        additional_special_tokens=[t for t, _ in SPECIALS],
        model_max_length=32768,
    )
    tokenizer.chat_template = CHAT_TEMPLATE
    image_processor = Qwen2VLImageProcessor(
        min_pixels=56 * 56,
        max_pixels=28 * 28 * 1280,
        patch_size=14,
        temporal_patch_size=2,
        merge_size=2,
    )
    try:
        from transformers import Qwen2VLVideoProcessor

        video_processor = Qwen2VLVideoProcessor()
    except Exception:  # needs torchvision; not used here
        video_processor = None
    return Qwen2_5_VLProcessor(
        image_processor=image_processor,
        tokenizer=tokenizer,
        video_processor=video_processor,
        chat_template=CHAT_TEMPLATE,
    )


def tiny_config(tied: bool) -> Qwen2_5_VLConfig:
    text = dict(
        vocab_size=1024,
        hidden_size=64,
        intermediate_size=128,
        num_hidden_layers=2,
        num_attention_heads=4,
        num_key_value_heads=2,
        hidden_act="silu",
        max_position_embeddings=4096,
        rms_norm_eps=1e-6,
        rope_theta=1000000.0,
        rope_scaling={"type": "mrope", "mrope_section": [2, 3, 3]},
        tie_word_embeddings=tied,
        initializer_range=0.1,
        use_sliding_window=False,
        bos_token_id=990,
        eos_token_id=992,
    )
    vision = dict(
        depth=4,
        hidden_size=32,
        hidden_act="silu",
        intermediate_size=64,
        num_heads=2,
        in_channels=3,
        patch_size=14,
        spatial_merge_size=2,
        temporal_patch_size=2,
        window_size=112,
        out_hidden_size=64,
        fullatt_block_indexes=[1, 3],
        initializer_range=0.1,
    )
    cfg = Qwen2_5_VLConfig(
        text_config=text,
        vision_config=vision,
        image_token_id=IMAGE_ID,
        video_token_id=VIDEO_ID,
        vision_start_token_id=VSTART_ID,
        vision_end_token_id=VEND_ID,
        attn_implementation="eager",
        **text,
    )
    cfg._attn_implementation = "eager"
    return cfg


def randomize(model: torch.nn.Module, seed: int) -> None:
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, p in model.named_parameters():
            if "norm" in name or "ln_q" in name:
                p.copy_(torch.rand(p.shape, generator=g) + 0.5)
            elif name.endswith("bias"):
                p.copy_(torch.randn(p.shape, generator=g) * 0.1)
            else:
                p.copy_(torch.randn(p.shape, generator=g) * 0.1)
    if model.config.tie_word_embeddings:
        model.tie_weights()


def draw_image(w: int, h: int, seed: int) -> Image.Image:
    """A BEV-like picture: flat background, lanes, boxes, and a small noise patch."""
    rng = np.random.default_rng(seed)
    img = Image.new("RGB", (w, h), (40, 44, 52))
    d = ImageDraw.Draw(img)
    for i in range(3):
        x = int(w * (0.25 + 0.25 * i))
        d.line([(x, 0), (x + int(rng.integers(-20, 20)), h)], fill=(230, 230, 230), width=2)
    for _ in range(4):
        x0, y0 = int(rng.integers(0, w - 10)), int(rng.integers(0, h - 10))
        col = tuple(int(c) for c in rng.integers(0, 256, 3))
        d.rectangle([x0, y0, x0 + int(rng.integers(6, 24)), y0 + int(rng.integers(6, 24))], fill=col)
    arr = np.array(img)
    ph, pw = min(20, h // 3), min(20, w // 3)
    arr[h // 2 : h // 2 + ph, w // 3 : w // 3 + pw] = rng.integers(0, 256, (ph, pw, 3), dtype=np.uint8)
    return Image.fromarray(arr)


def save_checkpoint(model, processor, out: Path, variant: str) -> None:
    if out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True)
    model.generation_config.eos_token_id = EOS_IDS
    model.generation_config.pad_token_id = 990
    model.generation_config.bos_token_id = 990
    model.generation_config.do_sample = False
    if variant == "tied":
        model.save_pretrained(out, safe_serialization=True)
        processor.save_pretrained(out, save_jinja_files=True)
    else:
        model.save_pretrained(out, safe_serialization=True)
        processor.save_pretrained(out, save_jinja_files=False)
        # Re-shard with the in-memory (>= 4.52) tensor names.
        sd = load_file(str(out / "model.safetensors"))
        os.remove(out / "model.safetensors")
        renamed = {}
        for k, v in sd.items():
            if k.startswith("visual."):
                k = "model." + k
            elif k.startswith("model."):
                k = "model.language_model." + k[len("model.") :]
            renamed[k] = v.contiguous()
        keys = sorted(renamed)
        shards = [
            [k for k in keys if k.startswith("model.visual.")],
            [k for k in keys if not k.startswith("model.visual.")],
        ]
        weight_map, total = {}, 0
        for i, ks in enumerate(shards):
            fname = f"model-{i + 1:05d}-of-{len(shards):05d}.safetensors"
            save_file({k: renamed[k] for k in ks}, str(out / fname), metadata={"format": "pt"})
            for k in ks:
                weight_map[k] = fname
                total += renamed[k].numel() * renamed[k].element_size()
        (out / "model.safetensors.index.json").write_text(
            json.dumps({"metadata": {"total_size": total}, "weight_map": weight_map}, indent=2)
        )
        # config.json in the official 4.49 layout (a): flat text fields, rope_scaling "mrope".
        cfg = json.loads((out / "config.json").read_text())
        text = cfg.pop("text_config")
        vision = cfg.pop("vision_config")
        flat = {
            "architectures": ["Qwen2_5_VLForConditionalGeneration"],
            "model_type": "qwen2_5_vl",
            "attention_dropout": 0.0,
            "bos_token_id": 990,
            "eos_token_id": 992,
            "vision_start_token_id": VSTART_ID,
            "vision_end_token_id": VEND_ID,
            "vision_token_id": 1002,
            "image_token_id": IMAGE_ID,
            "video_token_id": VIDEO_ID,
            "hidden_act": "silu",
            "hidden_size": text["hidden_size"],
            "initializer_range": text["initializer_range"],
            "intermediate_size": text["intermediate_size"],
            "max_position_embeddings": text["max_position_embeddings"],
            "max_window_layers": text["max_window_layers"],
            "num_attention_heads": text["num_attention_heads"],
            "num_hidden_layers": text["num_hidden_layers"],
            "num_key_value_heads": text["num_key_value_heads"],
            "rms_norm_eps": text["rms_norm_eps"],
            "rope_theta": text["rope_theta"],
            "sliding_window": 4096,
            "tie_word_embeddings": False,
            "torch_dtype": "float32",
            "transformers_version": "4.49.0",
            "use_cache": True,
            "use_sliding_window": False,
            # Official 4.49-era vision keys (in_chans / spatial_patch_size as the Hub files).
            "vision_config": {
                "depth": vision["depth"],
                "hidden_act": vision["hidden_act"],
                "hidden_size": vision["hidden_size"],
                "intermediate_size": vision["intermediate_size"],
                "num_heads": vision["num_heads"],
                "in_chans": 3,
                "out_hidden_size": vision["out_hidden_size"],
                "patch_size": vision["patch_size"],
                "spatial_merge_size": vision["spatial_merge_size"],
                "spatial_patch_size": vision["patch_size"],
                "window_size": vision["window_size"],
                "fullatt_block_indexes": vision["fullatt_block_indexes"],
                "tokens_per_second": vision["tokens_per_second"],
                "temporal_patch_size": vision["temporal_patch_size"],
                "initializer_range": vision["initializer_range"],
            },
            "rope_scaling": {"type": "mrope", "mrope_section": [2, 3, 3]},
            "vocab_size": text["vocab_size"],
        }
        (out / "config.json").write_text(json.dumps(flat, indent=2))


def pixel_weights(n: int) -> torch.Tensor:
    """Weights of the order-sensitive checksum: (i mod 1009) + 1."""
    return (torch.arange(n, dtype=torch.float64) % 1009) + 1.0


def f32(t: torch.Tensor) -> torch.Tensor:
    return t.detach().to(torch.float32).contiguous()


def make_case(ckpt: Path, case_dir: Path, w: int, h: int, seed: int, prompt: str, n_new: int,
              pixel_row_step: int) -> dict:
    if case_dir.exists():
        shutil.rmtree(case_dir)
    case_dir.mkdir(parents=True)
    img = draw_image(w, h, seed)
    img.save(case_dir / "image.png")
    img = Image.open(case_dir / "image.png").convert("RGB")

    model, info = Qwen2_5_VLForConditionalGeneration.from_pretrained(
        ckpt, dtype=torch.float32, attn_implementation="eager", output_loading_info=True
    )
    model.eval()
    # Every tensor on disk must have been used (the renamed / sharded checkpoint included).
    assert not info["missing_keys"] and not info["unexpected_keys"], info
    processor = Qwen2_5_VLProcessor.from_pretrained(ckpt)
    # The slow (PIL/numpy) image processor is the reference; the tokenizer stays the fast one.
    processor.image_processor = Qwen2VLImageProcessor.from_pretrained(ckpt)
    assert type(processor.tokenizer).__name__ == "Qwen2TokenizerFast"
    assert type(processor.image_processor).__name__ == "Qwen2VLImageProcessor"
    messages = [{"role": "user", "content": [{"type": "image"}, {"type": "text", "text": prompt}]}]
    text = processor.apply_chat_template(messages, tokenize=False, add_generation_prompt=True)
    inputs = processor(text=[text], images=[img], return_tensors="pt")
    ids = inputs["input_ids"]
    grid = inputs["image_grid_thw"]
    pix = inputs["pixel_values"]
    with torch.no_grad():
        vis = model.model.visual(pix, grid_thw=grid)
        pos, delta = model.model.get_rope_index(ids, grid, None, attention_mask=inputs["attention_mask"])
        out = model(**inputs)
        logits = out.logits[0]
        gen_cfg = copy.deepcopy(model.generation_config)
        gen_cfg.eos_token_id = None
        gen = model.generate(
            **inputs,
            generation_config=gen_cfg,
            max_new_tokens=n_new,
            do_sample=False,
            output_logits=True,
            return_dict_in_generate=True,
        )
    new_tokens = gen.sequences[0, ids.shape[1] :]
    step_logits = torch.stack([l[0] for l in gen.logits])  # [n_new, vocab]
    seq = ids.shape[1]
    pos_sel = sorted(set(list(range(0, seq, 4)) + [seq - 1]))
    step_sel = sorted(set(list(range(0, n_new, 4)) + [n_new - 1]))
    pix_rows = list(range(0, pix.shape[0], pixel_row_step))
    # The first generated step's logits are the prefill's last row.
    assert torch.allclose(step_logits[0], logits[-1], atol=1e-5)
    tensors = {
        "input_ids": ids[0].to(torch.int64).contiguous(),
        "image_grid_thw": grid[0].to(torch.int64).contiguous(),
        "pixel_values": f32(pix[pix_rows]),
        "pixel_rows": torch.tensor(pix_rows, dtype=torch.int64),
        # Checksums over the full array: sum, sum |v|, and an order-sensitive weighted sum.
        "pixel_sum": torch.tensor(
            [
                pix.double().sum().item(),
                pix.double().abs().sum().item(),
                (pix.double().reshape(-1) * pixel_weights(pix.numel())).sum().item(),
            ],
            dtype=torch.float64,
        ),
        "vision_output": f32(vis),
        "position_ids": pos[:, 0, :].to(torch.int64).contiguous(),
        "rope_delta": delta.reshape(-1).to(torch.int64).contiguous(),
        "prefill_logits": f32(logits[pos_sel]),
        "prefill_positions": torch.tensor(pos_sel, dtype=torch.int64),
        "step_logits": f32(step_logits[step_sel]),
        "step_indices": torch.tensor(step_sel, dtype=torch.int64),
        "greedy_tokens": new_tokens.to(torch.int64).contiguous(),
    }
    save_file(tensors, str(case_dir / "ref.safetensors"))
    meta = {
        "checkpoint": ckpt.name,
        "image": "image.png",
        "width": w,
        "height": h,
        "prompt": prompt,
        "rendered_prompt": text,
        "max_new_tokens": n_new,
        "generated_text": processor.tokenizer.decode(new_tokens, skip_special_tokens=False),
        "num_image_tokens": int((ids == IMAGE_ID).sum()),
        "seq_len": int(seq),
        "transformers": transformers.__version__,
        "torch": torch.__version__,
    }
    (case_dir / "case.json").write_text(json.dumps(meta, indent=2, ensure_ascii=False))
    return meta


def make_resize_case(ckpt: Path, case_dir: Path, w: int, h: int, seed: int) -> dict:
    """Pixel values only, for an image whose size is not a multiple of 28 (PIL bicubic resize)."""
    if case_dir.exists():
        shutil.rmtree(case_dir)
    case_dir.mkdir(parents=True)
    draw_image(w, h, seed).save(case_dir / "image.png")
    img = Image.open(case_dir / "image.png").convert("RGB")
    ip = Qwen2VLImageProcessor.from_pretrained(ckpt)
    out = ip(images=[img], return_tensors="pt")
    pix, grid = out["pixel_values"], out["image_grid_thw"]
    rows = list(range(0, pix.shape[0], max(1, pix.shape[0] // 4)))[:4]
    tensors = {
        "image_grid_thw": grid[0].to(torch.int64).contiguous(),
        "pixel_values": f32(pix[rows]),
        "pixel_rows": torch.tensor(rows, dtype=torch.int64),
        "pixel_sum": torch.tensor(
            [
                pix.double().sum().item(),
                pix.double().abs().sum().item(),
                (pix.double().reshape(-1) * pixel_weights(pix.numel())).sum().item(),
            ],
            dtype=torch.float64,
        ),
    }
    save_file(tensors, str(case_dir / "ref.safetensors"))
    meta = {"checkpoint": ckpt.name, "width": w, "height": h, "grid": grid[0].tolist()}
    (case_dir / "case.json").write_text(json.dumps(meta, indent=2))
    return meta


def write_config_layouts(out: Path) -> None:
    """config.json of Qwen2.5-VL-3B-Instruct in the three layouts."""
    out.mkdir(parents=True, exist_ok=True)
    vision = {
        "depth": 32,
        "hidden_act": "silu",
        "hidden_size": 1280,
        "intermediate_size": 3420,
        "num_heads": 16,
        "in_chans": 3,
        "out_hidden_size": 2048,
        "patch_size": 14,
        "spatial_merge_size": 2,
        "spatial_patch_size": 14,
        "window_size": 112,
        "fullatt_block_indexes": [7, 15, 23, 31],
        "tokens_per_second": 2,
        "temporal_patch_size": 2,
    }
    layout_a = {
        "architectures": ["Qwen2_5_VLForConditionalGeneration"],
        "attention_dropout": 0.0,
        "bos_token_id": 151643,
        "eos_token_id": 151645,
        "vision_start_token_id": 151652,
        "vision_end_token_id": 151653,
        "vision_token_id": 151654,
        "image_token_id": 151655,
        "video_token_id": 151656,
        "hidden_act": "silu",
        "hidden_size": 2048,
        "initializer_range": 0.02,
        "intermediate_size": 11008,
        "max_position_embeddings": 128000,
        "max_window_layers": 70,
        "model_type": "qwen2_5_vl",
        "num_attention_heads": 16,
        "num_hidden_layers": 36,
        "num_key_value_heads": 2,
        "rms_norm_eps": 1e-06,
        "rope_theta": 1000000.0,
        "sliding_window": 32768,
        "tie_word_embeddings": True,
        "torch_dtype": "bfloat16",
        "transformers_version": "4.41.2",
        "use_cache": True,
        "use_sliding_window": False,
        "vision_config": vision,
        "rope_scaling": {"type": "mrope", "mrope_section": [16, 24, 24]},
        "vocab_size": 151936,
    }
    (out / "layout_a_flat_mrope.json").write_text(json.dumps(layout_a, indent=2))
    # Layout b: what transformers 4.57 writes after loading layout a.
    cfg = Qwen2_5_VLConfig.from_dict(copy.deepcopy(layout_a))
    (out / "layout_b_text_config.json").write_text(cfg.to_json_string(use_diff=False))
    # Layout c: transformers 5.x (text fields only under text_config, rope_parameters).
    text_c = {
        "vocab_size": 151936,
        "hidden_size": 2048,
        "intermediate_size": 11008,
        "num_hidden_layers": 36,
        "num_attention_heads": 16,
        "num_key_value_heads": 2,
        "hidden_act": "silu",
        "max_position_embeddings": 128000,
        "initializer_range": 0.02,
        "rms_norm_eps": 1e-06,
        "use_cache": True,
        "use_sliding_window": False,
        "sliding_window": None,
        "max_window_layers": 70,
        "layer_types": ["full_attention"] * 36,
        "attention_dropout": 0.0,
        "rope_parameters": {"rope_type": "default", "rope_theta": 1000000.0, "mrope_section": [16, 24, 24]},
        "bos_token_id": 151643,
        "eos_token_id": 151645,
        "pad_token_id": None,
        "tie_word_embeddings": True,
        "model_type": "qwen2_5_vl_text",
        "dtype": "bfloat16",
    }
    vision_c = dict(vision)
    vision_c.pop("in_chans")
    vision_c.pop("spatial_patch_size")
    vision_c.update({"in_channels": 3, "initializer_range": 0.02, "model_type": "qwen2_5_vl"})
    layout_c = {
        "architectures": ["Qwen2_5_VLForConditionalGeneration"],
        "model_type": "qwen2_5_vl",
        "dtype": "bfloat16",
        "image_token_id": 151655,
        "video_token_id": 151656,
        "vision_start_token_id": 151652,
        "vision_end_token_id": 151653,
        "text_config": text_c,
        "vision_config": vision_c,
        "tie_word_embeddings": True,
        "transformers_version": "5.0.0",
    }
    (out / "layout_c_v5.json").write_text(json.dumps(layout_c, indent=2))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default="tests/fixtures/qwen")
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(0)
    torch.set_num_threads(2)

    tok_dir = out / "_tok"
    tok_dir.mkdir(exist_ok=True)
    build_tokenizer(tok_dir / "tokenizer.json")
    processor = make_processor(tok_dir)

    for variant, seed in [("tied", 1), ("untied", 2)]:
        cfg = tiny_config(tied=variant == "tied")
        model = Qwen2_5_VLForConditionalGeneration(cfg).eval()
        randomize(model, seed)
        save_checkpoint(model, processor, out / variant, variant)
        for f in ["vocab.json", "merges.txt"]:  # slow-tokenizer files; tokenizer.json is enough
            (out / variant / f).unlink(missing_ok=True)
    shutil.rmtree(tok_dir)

    prompt = "Plan six waypoints [(x, y), ...] for 12.5 m/s, turn left."
    cases = [
        # (name, checkpoint, width, height, seed, prompt, new tokens, pixel row step)
        ("tied_112x112", "tied", 112, 112, 11, prompt, 20, 8),
        ("tied_224x168", "tied", 224, 168, 12, "What is in the picture?", 20, 16),
        ("untied_112x224", "untied", 112, 224, 13, prompt, 20, 16),
    ]
    summary = {}
    for name, ck, w, h, seed, p, n, step in cases:
        meta = make_case(out / ck, out / "cases" / name, w, h, seed, p, n, step)
        summary[name] = {k: meta[k] for k in ["checkpoint", "width", "height", "seq_len", "num_image_tokens"]}
        print(name, summary[name], repr(meta["generated_text"][:60]))
    # Sizes that are not multiples of 28: up-, down- and max_pixels-limited resizes.
    for name, w, h, seed in [("resize_130x100", 130, 100, 21), ("resize_700x90", 700, 90, 22),
                             ("resize_1100x1000", 1100, 1000, 23)]:
        print(name, make_resize_case(out / "tied", out / "cases" / name, w, h, seed))
    write_config_layouts(out / "configs")
    total = sum(f.stat().st_size for f in out.rglob("*") if f.is_file())
    print(f"total fixture size: {total / 1e6:.2f} MB")


if __name__ == "__main__":
    main()
