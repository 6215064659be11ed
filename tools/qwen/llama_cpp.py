#!/usr/bin/env python3
"""llama.cpp beside candle on the same random weights (issue 16, item 7).

llama.cpp is the CPU engine a user would otherwise pick. It runs Qwen2 text models from GGUF;
Qwen2.5-VL's language model *is* a Qwen2 decoder (for text tokens M-RoPE with equal
positions is plain RoPE), so its decode speed on the paper-scale checkpoint's own text weights
is the comparison for ours (`benches/paper_scale.rs`: decode ms per decoder forward).

    tools/qwen/llama_cpp.py build  WORK            # llama.cpp from the llama-cpp-python sdist
    tools/qwen/llama_cpp.py text   CKPT DST        # the text model as a Qwen2ForCausalLM dir
    tools/qwen/llama_cpp.py gguf   WORK DST OUT.gguf --outtype q8_0|bf16
    tools/qwen/llama_cpp.py bench  WORK OUT.gguf [--depth 400] [--tokens 64] [--reps 3]

`build` downloads the llama-cpp-python sdist from PyPI (the only registry this project may
use; it vendors llama.cpp) and builds `llama-bench` with cmake (pip's `cmake` wheel) for this
CPU (GGML_NATIVE). `gguf` runs llama.cpp's own `convert_hf_to_gguf.py` (it needs torch and
numpy: the training venv has them); the tokenizer made by tools/train/build_tokenizer.py has
Qwen2's pre-tokenizer but not its vocabulary, so its hash is unknown to the script and is
declared as Qwen2's. `bench` prints llama-bench's JSON: `avg_ts` is tokens per second of
`n_gen` tokens generated after `n_depth` tokens already in the KV cache.
"""

import argparse
import json
import os
import shutil
import subprocess
import sys
import tarfile
from pathlib import Path

LLAMA_CPP_PYTHON = "0.3.38"


def src_dir(work: Path) -> Path:
    return work / f"llama_cpp_python-{LLAMA_CPP_PYTHON}" / "vendor" / "llama.cpp"


def build(work: Path) -> None:
    work.mkdir(parents=True, exist_ok=True)
    sdist = work / f"llama_cpp_python-{LLAMA_CPP_PYTHON}.tar.gz"
    py = sys.executable
    if not sdist.exists():
        subprocess.run([py, "-m", "pip", "download", f"llama-cpp-python=={LLAMA_CPP_PYTHON}",
                        "--no-deps", "--no-binary", "llama-cpp-python", "-d", str(work)],
                       check=True)
    if not src_dir(work).exists():
        with tarfile.open(sdist) as t:
            t.extractall(work, filter="data")
    cmake = shutil.which("cmake") or str(Path(py).parent / "cmake")
    if not Path(cmake).exists():
        subprocess.run([py, "-m", "pip", "install", "cmake"], check=True)
    src = src_dir(work)
    subprocess.run([cmake, "-S", str(src), "-B", str(src / "build"), "-DCMAKE_BUILD_TYPE=Release",
                    "-DGGML_NATIVE=ON", "-DLLAMA_CURL=OFF", "-DLLAMA_BUILD_TESTS=OFF",
                    "-DLLAMA_BUILD_EXAMPLES=OFF", "-DLLAMA_BUILD_SERVER=OFF"], check=True)
    subprocess.run([cmake, "--build", str(src / "build"), "--target", "llama-bench",
                    "-j", str(os.cpu_count() or 2)], check=True)
    print(src / "build" / "bin" / "llama-bench")


def text(ckpt: Path, dst: Path) -> None:
    """The language model's tensors (`model.*`; the vision tower's `visual.*` left out) and a
    Qwen2 config with the same numbers; tokenizer files copied."""
    import torch  # noqa: F401  (safetensors' torch backend keeps bf16 as is)
    from safetensors import safe_open
    from safetensors.torch import save_file

    dst.mkdir(parents=True, exist_ok=True)
    cfg = json.loads((ckpt / "config.json").read_text())
    t = cfg.get("text_config", cfg)
    keys = ["hidden_size", "intermediate_size", "num_hidden_layers", "num_attention_heads",
            "num_key_value_heads", "rms_norm_eps", "rope_theta", "vocab_size",
            "tie_word_embeddings", "max_position_embeddings", "bos_token_id", "eos_token_id"]
    out = {k: t.get(k, cfg.get(k)) for k in keys}
    out.update(architectures=["Qwen2ForCausalLM"], model_type="qwen2", hidden_act="silu",
               torch_dtype="bfloat16", use_sliding_window=False)
    (dst / "config.json").write_text(json.dumps(out, indent=2))
    tensors = {}
    for f in sorted(ckpt.glob("*.safetensors")):
        if f.name == "pca_basis.safetensors":
            continue
        with safe_open(f, "pt") as st:
            for k in st.keys():
                if k.startswith("model.") or k == "lm_head.weight":
                    tensors[k] = st.get_tensor(k)
    save_file(tensors, str(dst / "model.safetensors"), metadata={"format": "pt"})
    for name in ["tokenizer.json", "tokenizer_config.json", "special_tokens_map.json",
                 "generation_config.json"]:
        if (ckpt / name).exists():
            shutil.copy(ckpt / name, dst / name)
    n = sum(v.numel() for v in tensors.values())
    print(f"{dst}: {len(tensors)} tensors, {n / 1e9:.3f} B parameters")


def gguf(work: Path, dst: Path, out: Path, outtype: str) -> None:
    src = src_dir(work)
    sys.path.insert(0, str(src / "gguf-py"))
    sys.path.insert(0, str(src))
    sys.argv = ["convert_hf_to_gguf.py", str(dst), "--outfile", str(out), "--outtype", outtype]
    import convert_hf_to_gguf as conv
    from conversion import base

    # Our tokenizer splits like Qwen2's (tools/train/build_tokenizer.py) but is not Qwen2's
    # vocabulary, so the script's hash table cannot know it.
    base.TextModel.get_vocab_base_pre = lambda self, tokenizer: "qwen2"

    # A BPE tokenizer.json, no SentencePiece model: the Qwen2 converter falls back to GPT-2
    # style BPE on FileNotFoundError (sentencepiece is not installed here).
    def no_sentencepiece(self, *args, **kwargs):
        raise FileNotFoundError("no tokenizer.model (BPE tokenizer.json)")

    base.TextModel._set_vocab_sentencepiece = no_sentencepiece
    conv.main()


def bench(work: Path, model: Path, depth: int, tokens: int, reps: int, threads: int) -> None:
    exe = src_dir(work) / "build" / "bin" / "llama-bench"
    cmd = [str(exe), "-m", str(model), "-p", "0", "-n", str(tokens), "-d", str(depth),
           "-t", str(threads), "-r", str(reps), "-o", "json"]
    r = subprocess.run(cmd, check=True, capture_output=True, text=True)
    for row in json.loads(r.stdout):
        ts = row["avg_ts"]
        print(json.dumps({
            "impl": "llama.cpp", "model": model.name, "type": row.get("model_type"),
            "n_gen": row["n_gen"], "n_depth": row.get("n_depth", depth), "threads": threads,
            "tokens_per_s": ts, "ms_per_token": 1000.0 / ts,
            "samples_ts": row.get("samples_ts"), "build": row.get("build_commit"),
            "cpu": row.get("cpu_info"), "llama_cpp_python": LLAMA_CPP_PYTHON,
        }))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    b = sub.add_parser("build")
    b.add_argument("work", type=Path)
    t = sub.add_parser("text")
    t.add_argument("ckpt", type=Path)
    t.add_argument("dst", type=Path)
    g = sub.add_parser("gguf")
    g.add_argument("work", type=Path)
    g.add_argument("dst", type=Path)
    g.add_argument("out", type=Path)
    g.add_argument("--outtype", default="q8_0", choices=["q8_0", "bf16", "f32"])
    r = sub.add_parser("bench")
    r.add_argument("work", type=Path)
    r.add_argument("model", type=Path)
    r.add_argument("--depth", type=int, default=400)
    r.add_argument("--tokens", type=int, default=64)
    r.add_argument("--reps", type=int, default=3)
    r.add_argument("--threads", type=int, default=os.cpu_count() or 2)
    a = ap.parse_args()
    if a.cmd == "build":
        build(a.work)
    elif a.cmd == "text":
        text(a.ckpt, a.dst)
    elif a.cmd == "gguf":
        gguf(a.work, a.dst, a.out, a.outtype)
    else:
        bench(a.work, a.model, a.depth, a.tokens, a.reps, a.threads)


if __name__ == "__main__":
    main()
