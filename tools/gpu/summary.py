#!/usr/bin/env python3
"""Summary of a tools/gpu/check.sh run: DIR/summary.json and DIR/summary.md.

    tools/gpu/summary.py DIR

Reads what check.sh leaves in DIR (python3 standard library only):
  machine.json         device, dtype, GPU (name, driver, memory, compute capability), commit
  steps.jsonl          one line per step: name, status, seconds, log
  logs/parity-*.log    the parity tests' output (the per-case max diffs are parsed from it)
  bench-<m>.json       gpu_check plan-bench: per-stage times and plans/s at batch 1 and 8
  loadtest-<m>.json    bevvlm loadtest --json-out: closed-loop concurrency 1 and 8
  mem-*-<m>.txt        nvidia-smi memory.used samples (MiB) during the bench / loadtest
and checks the issue's targets: f32 parity (<= 1e-4, the tests' own assertion), the 3B
checkpoint under 1.5 s at batch 1, batch 8 at >= 5x the throughput of batch 1.
"""

import json
import re
import sys
from pathlib import Path

TARGET_3B_BATCH1_S = 1.5
TARGET_BATCH8_SPEEDUP = 5.0


def read_json(p):
    try:
        return json.loads(Path(p).read_text())
    except (OSError, ValueError):
        return None


def read_steps(d):
    steps = []
    p = d / "steps.jsonl"
    if p.exists():
        for line in p.read_text().splitlines():
            line = line.strip()
            if line:
                try:
                    steps.append(json.loads(line))
                except ValueError:
                    pass
    return steps


def peak_mib(p):
    try:
        vals = [float(v) for v in Path(p).read_text().split() if re.fullmatch(r"[0-9.]+", v)]
    except OSError:
        return None
    return max(vals) if vals else None


# eprintln! lines of tests/qwen_parity.rs and the test harness result lines
CASE_RE = re.compile(
    r"(?P<case>[A-Za-z0-9_]+): pixels .*vision (?P<vision>[0-9.e+-]+), prefill logits (?P<prefill>[0-9.e+-]+), "
    r"decode logits (?P<decode>[0-9.e+-]+), tokens (?P<ok>\d+)/(?P<n>\d+)"
)
BF16_RE = re.compile(
    r"(?P<case>[A-Za-z0-9_]+) (?P<dtype>BF16|F16): vision (?P<vision>[0-9.e+-]+), prefill logits (?P<prefill>[0-9.e+-]+)"
)
RESULT_RE = re.compile(r"^test result: (?P<status>\w+)\. (?P<passed>\d+) passed; (?P<failed>\d+) failed")


def parse_parity(log):
    out = {"cases": {}, "passed": 0, "failed": 0, "results": []}
    try:
        text = Path(log).read_text(errors="replace")
    except OSError:
        return None
    for line in text.splitlines():
        m = CASE_RE.search(line)
        if m:
            out["cases"][m["case"]] = {
                "vision_max_abs": float(m["vision"]),
                "prefill_logits_max_abs": float(m["prefill"]),
                "decode_logits_max_abs": float(m["decode"]),
                "tokens_matching": f"{m['ok']}/{m['n']}",
            }
        m = BF16_RE.search(line)
        if m:
            c = out["cases"].setdefault(m["case"], {})
            c["vision_rel"] = float(m["vision"])
            c["prefill_logits_rel"] = float(m["prefill"])
        m = RESULT_RE.search(line)
        if m:
            out["passed"] += int(m["passed"])
            out["failed"] += int(m["failed"])
            out["results"].append(m["status"])
    return out


def level(lt, conc):
    """The closed-loop level of `conc` requests in flight from a loadtest JSON."""
    if not lt:
        return None
    levels = lt.get("levels") or lt.get("report", {}).get("levels") or []
    for lv in levels:
        mode = lv.get("config", {}).get("mode", {})
        c = None
        if isinstance(mode, dict):
            c = mode.get("Closed", mode.get("closed", mode.get("concurrency")))
            if isinstance(c, dict):
                c = c.get("concurrency")
        if c is None:
            m = re.search(r"(\d+)", str(lv.get("label", "")))
            c = int(m.group(1)) if m and "rps" not in str(lv.get("label", "")) else None
        if c == conc:
            lat = lv.get("latency_ok", {})
            srv = lv.get("server") or {}
            return {
                "ok": lv.get("ok"),
                "errors": lv.get("errors"),
                "ok_per_s": lv.get("achieved_ok_rps"),
                "p50_ms": lat.get("p50_ms"),
                "p99_ms": lat.get("p99_ms"),
                "batch_size_mean": srv.get("batch_size_mean"),
                "server_stage_mean_ms": srv.get("stage_mean_ms"),
            }
    return None


def summarize(d):
    d = Path(d)
    machine = read_json(d / "machine.json") or {}
    steps = read_steps(d)
    parity = {}
    for name in ["parity-f32", "batch-parity-f32", "parity-bf16"]:
        p = parse_parity(d / "logs" / f"{name}.log")
        if p is not None:
            st = next((s for s in steps if s.get("name") == name), {})
            p["status"] = st.get("status", "missing")
            parity[name] = p
    models = {}
    for m in ["medium", "3b"]:
        bench = read_json(d / f"bench-{m}.json")
        lt = read_json(d / f"loadtest-{m}.json")
        if bench is None and lt is None:
            continue
        entry = {"bench": None, "loadtest": {}, "gpu_mem_peak_mib": {}}
        if bench:
            rows = {b["batch"]: b for b in bench.get("batches", [])}
            entry["bench"] = {
                "model_id": bench.get("model_id"),
                "dtype": bench.get("dtype"),
                "device": bench.get("device"),
                "pick_path": bench.get("pick_path"),
                "load_s": bench.get("load_s"),
                "batches": {
                    str(k): {
                        key: v.get(key)
                        for key in [
                            "wall_ms",
                            "vision_ms",
                            "prefill_ms",
                            "decode_ms",
                            "generated_tokens",
                            "plans_per_s",
                            "fallbacks",
                        ]
                    }
                    for k, v in sorted(rows.items())
                },
            }
            if 1 in rows and 8 in rows and rows[1].get("plans_per_s"):
                entry["bench"]["batch8_vs_batch1_throughput"] = rows[8]["plans_per_s"] / rows[1]["plans_per_s"]
        for c in [1, 8]:
            entry["loadtest"][str(c)] = level(lt, c)
        for what in ["bench", "loadtest"]:
            entry["gpu_mem_peak_mib"][what] = peak_mib(d / f"mem-{what}-{m}.txt")
        models[m] = entry

    targets = {}
    if "parity-f32" in parity:
        targets["f32_parity_le_1e-4"] = parity["parity-f32"]["status"] == "ok"
    if "batch-parity-f32" in parity:
        targets["batched_parity"] = parity["batch-parity-f32"]["status"] == "ok"
    b3 = (models.get("3b") or {}).get("bench") or {}
    r1 = (b3.get("batches") or {}).get("1")
    if r1 and r1.get("wall_ms") is not None:
        targets["3b_batch1_under_1.5s"] = r1["wall_ms"] / 1e3 < TARGET_3B_BATCH1_S
    if b3.get("batch8_vs_batch1_throughput") is not None:
        targets["3b_batch8_ge_5x_batch1"] = b3["batch8_vs_batch1_throughput"] >= TARGET_BATCH8_SPEEDUP
    return {
        "machine": machine,
        "steps": steps,
        "parity": parity,
        "models": models,
        "targets": targets,
        "all_steps_ok": all(s.get("status") == "ok" for s in steps if s.get("name") != "summary"),
    }


def fmt(v, nd=1):
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.{nd}f}"
    return str(v)


def sci(v):
    return "-" if v is None else f"{v:.2e}"


def markdown(s):
    m = s["machine"]
    lines = [
        f"# GPU check: {m.get('device', '?')} ({m.get('dtype', '?')}), commit {m.get('commit', '?')}",
        "",
        f"- GPU: {m.get('gpu') or 'none'}",
        f"- CPU: {m.get('cpu', '?')} ({m.get('cores', '?')} cores), {m.get('date', '')}",
        "",
        "## Steps",
        "",
        "| step | status | seconds |",
        "|---|---|---|",
    ]
    for st in s["steps"]:
        lines.append(f"| {st.get('name')} | {st.get('status')} | {fmt(st.get('seconds'))} |")
    lines += ["", "## Parity (max abs diff vs transformers f32; bf16: relative to the largest value)", ""]
    lines += ["| run | status | case | vision | prefill logits | decode logits | tokens |", "|---|---|---|---|---|---|---|"]
    for name, p in s["parity"].items():
        if not p["cases"]:
            lines.append(f"| {name} | {p['status']} ({p['passed']} passed, {p['failed']} failed) | | | | | |")
        for case, c in p["cases"].items():
            # bf16: the diffs relative to the largest reference value (what the test bounds)
            vis = c.get("vision_rel", c.get("vision_max_abs"))
            pre = c.get("prefill_logits_rel", c.get("prefill_logits_max_abs"))
            dec = c.get("decode_logits_max_abs")
            lines.append(
                f"| {name} | {p['status']} | {case} | {sci(vis)} | {sci(pre)} | {sci(dec)} | "
                f"{c.get('tokens_matching', '-')} |"
            )
    for name, e in s["models"].items():
        b = e.get("bench") or {}
        lines += ["", f"## {name}: {b.get('model_id', '')} ({b.get('dtype', '')} on {b.get('device', '')}, "
                  f"tokens picked on the {str(b.get('pick_path', '?')).lower()})", ""]
        lines += ["| batch | wall (ms) | vision (ms) | prefill (ms) | decode (ms) | tokens | plans/s | fallbacks |",
                  "|---|---|---|---|---|---|---|---|"]
        for k, r in (b.get("batches") or {}).items():
            lines.append(
                f"| {k} | {fmt(r['wall_ms'])} | {fmt(r['vision_ms'])} | {fmt(r['prefill_ms'])} | "
                f"{fmt(r['decode_ms'])} | {fmt(r['generated_tokens'])} | {fmt(r['plans_per_s'], 2)} | {fmt(r['fallbacks'])} |"
            )
        if b.get("batch8_vs_batch1_throughput") is not None:
            lines.append(f"\nbatch 8 / batch 1 throughput: {b['batch8_vs_batch1_throughput']:.2f}x")
        lines += ["", "| loadtest concurrency | OK | errors | OK/s | p50 (ms) | p99 (ms) | mean batch |", "|---|---|---|---|---|---|---|"]
        for c, r in e["loadtest"].items():
            if r:
                lines.append(
                    f"| {c} | {fmt(r['ok'])} | {fmt(r['errors'])} | {fmt(r['ok_per_s'], 2)} | "
                    f"{fmt(r['p50_ms'])} | {fmt(r['p99_ms'])} | {fmt(r['batch_size_mean'], 2)} |"
                )
            else:
                lines.append(f"| {c} | - | - | - | - | - | - |")
        mem = e["gpu_mem_peak_mib"]
        lines.append(f"\nGPU memory peak (MiB): bench {fmt(mem.get('bench'), 0)}, loadtest {fmt(mem.get('loadtest'), 0)}")
    lines += ["", "## Targets", ""]
    if m.get("device") == "cpu":
        lines += ["(a dry run on the CPU with a shrunk 3B checkpoint: the speed targets are the GPU's and",
                  "are not measured here; the parity targets hold as they do on the CPU)", ""]
    if not s["targets"]:
        lines.append("- (none measured)")
    for k, v in s["targets"].items():
        lines.append(f"- {k}: {'met' if v else 'NOT met'}")
    return "\n".join(lines) + "\n"


def main():
    if len(sys.argv) != 2:
        print(__doc__, file=sys.stderr)
        sys.exit(2)
    d = Path(sys.argv[1])
    s = summarize(d)
    (d / "summary.json").write_text(json.dumps(s, indent=2) + "\n")
    (d / "summary.md").write_text(markdown(s))
    print(f"wrote {d / 'summary.json'} and {d / 'summary.md'}")


if __name__ == "__main__":
    main()
