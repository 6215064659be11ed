#!/usr/bin/env python3
"""Builds the small byte-level BPE `tokenizer.json` of the from-scratch BEV-VLM planner model.

    .venv/bin/python tools/train/build_tokenizer.py --out tools/train/tokenizer.json \
        [--bevvlm-json models/default/bevvlm.json] [--corpus extra.txt ...]

Design (reusing tools/qwen/make_fixtures.py's approach):

* byte-level BPE (any UTF-8 text encodes; `decode(encode(s)) == s`), trained with the
  `tokenizers` library on a small corpus: the Qwen system prompt, the planner prompt templates
  with their placeholders filled in, the driving commands and waypoint strings;
* the pre-tokenizer is Qwen2's split regex with two changes that make numbers come out one
  token per character: every digit is its own piece (as in Qwen2), and every punctuation
  character is its own piece (Qwen2 groups runs such as `),(`). So `[(12.34,-0.50)]` is
  `[ ( 1 2 . 3 4 , - 0 . 5 0 ) ]` and the model writes numbers digit by digit;
* the Qwen2.5-VL special tokens (`<|endoftext|>` .. `<|video_pad|>`, plus the tool / FIM tokens of
  the Qwen2.5 vocabulary) in Qwen's order at ids `SPECIAL_BASE + k` inside the small vocabulary
  (`<|endoftext|>` = SPECIAL_BASE, `<|im_start|>` +1, `<|im_end|>` +2, `<|vision_start|>` +9,
  `<|vision_end|>` +10, `<|image_pad|>` +12, `<|video_pad|>` +13); unused ids below the vocab size
  are filler tokens so that every id the model can emit decodes.

The ids are written to `<out>.ids.json` next to the tokenizer for train.py (which puts them into
config.json: image_token_id, vision_start_token_id, ..., eos_token_id).
"""

import argparse
import json
from pathlib import Path

from tokenizers import Regex, Tokenizer, decoders, models, pre_tokenizers, trainers

VOCAB = 1024
SPECIAL_BASE = 990
# Qwen2.5 special tokens in vocabulary order (151643 ..).
SPECIAL_NAMES = [
    "<|endoftext|>",
    "<|im_start|>",
    "<|im_end|>",
    "<|object_ref_start|>",
    "<|object_ref_end|>",
    "<|box_start|>",
    "<|box_end|>",
    "<|quad_start|>",
    "<|quad_end|>",
    "<|vision_start|>",
    "<|vision_end|>",
    "<|vision_pad|>",
    "<|image_pad|>",
    "<|video_pad|>",
    "<tool_call>",
    "</tool_call>",
    "<|fim_prefix|>",
    "<|fim_middle|>",
    "<|fim_suffix|>",
    "<|fim_pad|>",
    "<|repo_name|>",
    "<|file_sep|>",
]
SPECIALS = [(t, SPECIAL_BASE + i) for i, t in enumerate(SPECIAL_NAMES)]
IDS = {t: i for t, i in SPECIALS}

# Qwen2's pre-tokenizer regex, with single punctuation characters instead of runs.
SPLIT_REGEX = (
    r"(?i:'s|'t|'re|'ve|'m|'ll|'d)|[^\r\n\p{L}\p{N}]?\p{L}+|\p{N}| ?[^\s\p{L}\p{N}]"
    r"|\s*[\r\n]+|\s+(?!\S)|\s+"
)

SYSTEM = "You are a helpful assistant."
DEFAULT_PROMPT = (
    "This is a BEV-HD map: the ego vehicle is at the centre facing right. Speed {speed} m/s, "
    "acceleration {accel} m/s2, yaw rate {yaw_rate} rad/s, command: {command}. Plan the next 3 "
    "seconds as six (x, y) waypoints in metres, 0.5 s apart."
)
# The prompt of models/default (bevvlm.json's prompt_template); kept in sync by train.py's check.
SHORT_PROMPT = (
    "BEV-HD map, ego at the centre facing right. Speed {speed} m/s, acceleration {accel} m/s2, "
    "yaw rate {yaw_rate} rad/s, command: {command}. Plan six (x, y) waypoints, 0.5 s apart."
)
COMMANDS = ["go straight", "turn left", "turn right", "none"]
EXTRA = [
    "Plan the ego trajectory for the next three seconds.",
    "Output six waypoints as [(x1,y1),...,(x6,y6)] in metres, x forward, y left.",
    "The ego vehicle drives on a road with lane dividers, road boundaries, stop lines, "
    "pedestrian crossings, vehicles and pedestrians.",
    "What is in the picture? Describe the scene and the trajectory.",
    "vx {vx} m/s, vy {vy} m/s",
]


def corpus(templates):
    import random

    rng = random.Random(0)
    # The chat template's role names follow <|im_start|> (special tokens are not part of the
    # BPE training text, so the roles are given on their own).
    out = [f"system\n{SYSTEM}", "user\n", "assistant\n"] * 200
    for i in range(400):
        t = templates[i % len(templates)]
        vals = dict(
            speed=f"{rng.uniform(0, 20):.1f}",
            vx=f"{rng.uniform(0, 20):.1f}",
            vy=f"{rng.uniform(-1, 1):.1f}",
            accel=f"{rng.uniform(-6, 4):.1f}",
            yaw_rate=f"{rng.uniform(-0.5, 0.5):.2f}",
            command=COMMANDS[i % 4],
        )
        out.append(t.format(**vals))
        pts = ",".join(f"({rng.uniform(0, 60):.2f},{rng.uniform(-20, 20):.2f})" for _ in range(6))
        out.append(f"[{pts}]")
    return out


def build(out: Path, templates, vocab_size: int = VOCAB, special_base: int = SPECIAL_BASE) -> dict:
    """Writes the tokenizer (and `<out>.ids.json`). `vocab_size` / `special_base` default to the
    embedded model's 1024 / 990; Qwen2.5's are 151936 / 151643 (the paper-scale bench's)."""
    specials = [(t, special_base + i) for i, t in enumerate(SPECIAL_NAMES)]
    ids_of = {t: i for t, i in specials}
    tok = Tokenizer(models.BPE())
    tok.pre_tokenizer = pre_tokenizers.Sequence(
        [
            pre_tokenizers.Split(Regex(SPLIT_REGEX), behavior="isolated", invert=False),
            pre_tokenizers.ByteLevel(add_prefix_space=False, use_regex=False),
        ]
    )
    tok.decoder = decoders.ByteLevel()
    trainer = trainers.BpeTrainer(
        vocab_size=min(special_base, 4096),
        initial_alphabet=pre_tokenizers.ByteLevel.alphabet(),
        show_progress=False,
        special_tokens=[],
    )
    tok.train_from_iterator(corpus(templates), trainer=trainer)
    data = json.loads(tok.to_str())
    vocab = data["model"]["vocab"]
    assert max(vocab.values()) < special_base, max(vocab.values())
    for text, i in specials:
        vocab[text] = i
    used = set(vocab.values())
    for i in range(vocab_size):
        if i not in used:
            vocab[f"~t{i}~"] = i
    assert sorted(vocab.values()) == list(range(vocab_size))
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
        for text, i in specials
    ]
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(data, ensure_ascii=False))

    check = Tokenizer.from_file(str(out))
    for text, i in specials:
        assert check.token_to_id(text) == i, text
    # One token per digit and per punctuation character; exact round trip.
    s = "[(12.34,-0.50),(0.00,3.75)]"
    enc = check.encode(s)
    assert len(enc.ids) == len(s), enc.tokens
    assert check.decode(enc.ids) == s
    for t in templates:
        p = t.format(speed="12.3", vx="12.3", vy="0.0", accel="-1.5", yaw_rate="0.05", command="turn left")
        assert check.decode(check.encode(p).ids) == p, p
    ids = {
        "vocab_size": vocab_size,
        "pad_token_id": ids_of["<|endoftext|>"],
        "bos_token_id": ids_of["<|endoftext|>"],
        "eos_token_id": ids_of["<|im_end|>"],
        "eos_token_ids": [ids_of["<|im_end|>"], ids_of["<|endoftext|>"]],
        "im_start_token_id": ids_of["<|im_start|>"],
        "vision_start_token_id": ids_of["<|vision_start|>"],
        "vision_end_token_id": ids_of["<|vision_end|>"],
        "vision_token_id": ids_of["<|vision_pad|>"],
        "image_token_id": ids_of["<|image_pad|>"],
        "video_token_id": ids_of["<|video_pad|>"],
        "special_tokens": [t for t, _ in specials],
    }
    Path(str(out) + ".ids.json").write_text(json.dumps(ids, indent=2) + "\n")
    return ids


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="tools/train/tokenizer.json")
    ap.add_argument("--bevvlm-json", help="also cover this bevvlm.json's prompt_template")
    ap.add_argument("--corpus", nargs="*", default=[], help="extra text files (one template per line)")
    ap.add_argument("--vocab-size", type=int, default=VOCAB)
    ap.add_argument("--special-base", type=int, default=SPECIAL_BASE,
                    help="id of <|endoftext|>, the first special token (Qwen2.5: 151643)")
    args = ap.parse_args()
    templates = [DEFAULT_PROMPT, SHORT_PROMPT] + EXTRA
    if args.bevvlm_json:
        templates.append(json.loads(Path(args.bevvlm_json).read_text())["prompt_template"])
    for f in args.corpus:
        templates += [l for l in Path(f).read_text().splitlines() if l.strip()]
    ids = build(Path(args.out), templates, args.vocab_size, args.special_base)
    tok = Tokenizer.from_file(args.out)
    sample = SHORT_PROMPT.format(speed="8.4", vx="8.4", vy="0.0", accel="-0.3", yaw_rate="0.00", command="go straight")
    print(f"wrote {args.out}: vocab {ids['vocab_size']}, {len(tok.encode(sample).ids)} tokens for {sample!r}")
    print(json.dumps({k: v for k, v in ids.items() if k != "special_tokens"}))


if __name__ == "__main__":
    main()
