#!/usr/bin/env python3
"""Checks behind deploy/validate.sh (run it, not this file, so the pinned tools are used).

Subcommands:
  split RENDERED CORE_OUT CRD_OUT   split a `kubectl kustomize` render into core Kubernetes kinds
                                    (validated by kubernetes-validate) and the operator CRDs it
                                    has no schema for (checked here instead)
  crds FILE...                      structural checks of ServiceMonitor / PrometheusRule objects
                                    (PromQL in rules is parsed)
  refs RENDERED ADAPTER_RULES       cross-object consistency of one rendered overlay
  adapter FILE                      Prometheus Adapter rules (Helm values) parse
  dashboard FILE                    Grafana dashboard structure + PromQL of every target
  rules-file PROMETHEUS_RULE OUT    write the PrometheusRule's .spec as a plain rules file

Every PromQL expression is parsed with promql-parser, and every bevvlm_* metric and label it
names is checked against the server's metric contract below (keep it in step with the code).
"""

from __future__ import annotations

import json
import re
import sys
from typing import Any, Iterable

import yaml

# ---- the server's contract ---------------------------------------------------------------------
# metric -> labels it carries (besides the target labels Prometheus adds)
COUNTERS = {
    "bevvlm_requests_total": {"method", "code"},
    "bevvlm_rejected_total": {"reason"},
    "bevvlm_expired_total": set(),
    "bevvlm_cancelled_total": set(),
    "bevvlm_generated_tokens_total": set(),
    "bevvlm_decode_steps_total": set(),
    "bevvlm_fallback_total": {"reason"},
    "bevvlm_deadline_cut_total": set(),
    "bevvlm_upload_timeouts_total": set(),
    "bevvlm_withdrawn_total": {"reason"},
}
HISTOGRAMS = {
    "bevvlm_request_duration_seconds": {"method"},
    "bevvlm_stage_duration_seconds": {"stage"},
    "bevvlm_queue_wait_seconds": set(),
    "bevvlm_batch_size": set(),
    "bevvlm_refusal_duration_seconds": {"code"},
    "bevvlm_time_to_first_token_seconds": set(),
    "bevvlm_step_tokens": set(),
    "bevvlm_request_decode_steps": set(),
}
GAUGES = {
    "bevvlm_queue_depth": set(),
    "bevvlm_model_info": {"model_id", "planner"},
    "bevvlm_ready": set(),
    "bevvlm_uploads_in_progress": set(),
    "bevvlm_live_sequences": set(),
}
LABEL_VALUES = {
    "stage": {"decode", "pca", "render", "queue", "vision", "prefill", "decode_tokens", "plan"},
    # the gRPC path without its leading "/" (src/server/layers.rs), "other" for anything else
    "method": {"bevvlm.v1.Planner/Plan", "bevvlm.v1.Planner/Render",
               "bevvlm.v1.Planner/GetModelInfo", "bevvlm.v1.Planner/PlanStream",
               "grpc.health.v1.Health/Check", "grpc.health.v1.Health/Watch", "other"},
}
REASON_VALUES = {
    "bevvlm_rejected_total": {"queue_full", "connection_uploads", "deadline", "unavailable"},
    "bevvlm_withdrawn_total": {"expired", "cancelled"},
}
GRPC_CODES = {
    "OK", "CANCELLED", "UNKNOWN", "INVALID_ARGUMENT", "DEADLINE_EXCEEDED", "NOT_FOUND",
    "ALREADY_EXISTS", "PERMISSION_DENIED", "RESOURCE_EXHAUSTED", "FAILED_PRECONDITION", "ABORTED",
    "OUT_OF_RANGE", "UNIMPLEMENTED", "INTERNAL", "UNAVAILABLE", "DATA_LOSS", "UNAUTHENTICATED",
}
# labels Prometheus (Operator) attaches to every scraped series
TARGET_LABELS = {"namespace", "pod", "job", "instance", "service", "endpoint", "container"}
# non-bevvlm series the rules may use
OTHER_METRICS = {"up"}

KNOWN_METRICS: dict[str, set[str]] = {}
KNOWN_METRICS.update(COUNTERS)
KNOWN_METRICS.update(GAUGES)
for _h, _labels in HISTOGRAMS.items():
    KNOWN_METRICS[_h + "_bucket"] = _labels | {"le"}
    KNOWN_METRICS[_h + "_sum"] = _labels
    KNOWN_METRICS[_h + "_count"] = _labels

# environment variables the server reads (each mirrors a `bevvlm serve` flag)
SERVER_ENV = {
    "BEVVLM_GRPC_ADDR", "BEVVLM_METRICS_ADDR", "BEVVLM_MODEL", "BEVVLM_PCA_BASIS",
    "BEVVLM_MAX_MESSAGE_BYTES", "BEVVLM_MAX_BATCH_SIZE", "BEVVLM_MAX_QUEUE_DELAY_MS",
    "BEVVLM_QUEUE_CAPACITY", "BEVVLM_DRAIN_TIMEOUT_S", "BEVVLM_LOG_FORMAT", "RUST_LOG",
    "BEVVLM_TLS_CERT", "BEVVLM_TLS_KEY", "BEVVLM_TLS_CLIENT_CA", "BEVVLM_DEVICE",
    # also read by `bevvlm serve` (src/cli/serve.rs)
    "BEVVLM_PLANNER", "BEVVLM_IMAGE_SIZE", "BEVVLM_EXTENT_M", "BEVVLM_MAX_GRID_DIM",
    "BEVVLM_MAX_CHANNELS", "BEVVLM_MAX_MAP_ELEMENTS", "BEVVLM_COMPUTE_THREADS",
    "BEVVLM_COMPUTE_NICE", "BEVVLM_CPU_MATMUL", "BEVVLM_UPLOAD_TIMEOUT_MS",
    "BEVVLM_MAX_UPLOADS_PER_CONNECTION", "BEVVLM_STATIC_BATCHING", "BEVVLM_MAX_BATCH_TOKENS",
    "BEVVLM_PREFILL_CHUNK_TOKENS",
}

CRD_KINDS = {("monitoring.coreos.com/v1", "ServiceMonitor"),
             ("monitoring.coreos.com/v1", "PrometheusRule")}

DURATION = re.compile(r"^([0-9]+(ms|s|m|h|d|w|y))+$")

errors: list[str] = []


def fail(msg: str) -> None:
    errors.append(msg)
    print(f"ERROR {msg}")


def note(msg: str) -> None:
    print(f"NOTE  {msg}")


def ok(msg: str) -> None:
    print(f"OK    {msg}")


def finish() -> int:
    return 1 if errors else 0


def load_all(path: str) -> list[dict]:
    with open(path) as f:
        return [d for d in yaml.safe_load_all(f) if d]


def kn(obj: dict) -> str:
    return f"{obj.get('kind')}/{obj.get('metadata', {}).get('name')}"


# ---- PromQL ------------------------------------------------------------------------------------

def check_promql(expr: str, where: str) -> None:
    import promql_parser as pp

    try:
        ast = pp.parse(expr)
    except Exception as e:  # promql-parser raises ValueError with the parser's message
        fail(f"{where}: PromQL does not parse: {e}: {expr!r}")
        return
    selectors: list[Any] = []

    def visit(node: Any) -> bool:
        if isinstance(node, pp.VectorSelector):
            selectors.append(node)
        return True

    pp.walk(ast, visit)
    for sel in selectors:
        name = sel.name
        if name is None:
            fail(f"{where}: selector without a metric name in {expr!r}")
            continue
        if not name.startswith("bevvlm_"):
            if name not in OTHER_METRICS:
                fail(f"{where}: unexpected non-bevvlm metric {name!r}")
            continue
        if name not in KNOWN_METRICS:
            fail(f"{where}: metric {name!r} is not in the server's metric contract")
            continue
        allowed = KNOWN_METRICS[name] | TARGET_LABELS
        for m in sel.matchers.matchers:
            if m.name == "__name__":
                continue
            if m.name not in allowed:
                fail(f"{where}: {name} has no label {m.name!r} (has {sorted(KNOWN_METRICS[name])})")
                continue
            op = str(m.op)
            literal = op.endswith("Equal")  # Equal / NotEqual; Re / NotRe are regexes
            values = LABEL_VALUES.get(m.name)
            if m.name == "code":
                values = GRPC_CODES
            if m.name == "reason":
                values = REASON_VALUES.get(name)
            if values is None or "$" in m.value:
                continue
            parts = [m.value] if literal else re.split(r"\|", m.value)
            for p in parts:
                if p and p not in values and not any(c in p for c in ".*+?[]()"):
                    fail(f"{where}: {name}{{{m.name}}} value {p!r} is not one of {sorted(values)}")


def grafana_expr(expr: str) -> str:
    """Substitute Grafana's variables so the query can be parsed."""
    expr = expr.replace("$__rate_interval", "5m").replace("$__interval", "1m")
    expr = expr.replace("$__range", "1h")
    return re.sub(r"\$\{?[A-Za-z_][A-Za-z0-9_]*\}?", ".*", expr)


# ---- split -------------------------------------------------------------------------------------

def cmd_split(rendered: str, core_out: str, crd_out: str) -> int:
    docs = load_all(rendered)
    core, crds = [], []
    for d in docs:
        (crds if (d.get("apiVersion"), d.get("kind")) in CRD_KINDS else core).append(d)
    with open(core_out, "w") as f:
        yaml.safe_dump_all(core, f, sort_keys=False)
    with open(crd_out, "w") as f:
        yaml.safe_dump_all(crds, f, sort_keys=False)
    for d in crds:
        note(f"{kn(d)} ({d['apiVersion']}) is an operator CRD that kubernetes-validate has no "
             f"schema for: checked by validate.py instead")
    print(f"      {len(core)} core object(s) -> kubernetes-validate, {len(crds)} CRD object(s) -> validate.py")
    return 0


# ---- CRDs --------------------------------------------------------------------------------------

def expect_keys(obj: dict, allowed: Iterable[str], where: str) -> None:
    extra = set(obj) - set(allowed)
    if extra:
        fail(f"{where}: unknown field(s) {sorted(extra)}")


def check_metadata(d: dict) -> None:
    md = d.get("metadata")
    if not isinstance(md, dict) or not md.get("name"):
        fail(f"{kn(d)}: metadata.name missing")
        return
    if not re.fullmatch(r"[a-z0-9]([-a-z0-9.]*[a-z0-9])?", md["name"]):
        fail(f"{kn(d)}: metadata.name is not a DNS subdomain")
    for k in ("labels", "annotations"):
        for lk, lv in (md.get(k) or {}).items():
            if not isinstance(lv, str):
                fail(f"{kn(d)}: metadata.{k}.{lk} must be a string")


def check_servicemonitor(d: dict) -> None:
    w = kn(d)
    expect_keys(d, {"apiVersion", "kind", "metadata", "spec"}, w)
    spec = d.get("spec") or {}
    expect_keys(spec, {"selector", "endpoints", "namespaceSelector", "jobLabel", "targetLabels",
                       "podTargetLabels", "sampleLimit", "scrapeProtocols"}, f"{w}.spec")
    sel = spec.get("selector") or {}
    if not (sel.get("matchLabels") or sel.get("matchExpressions")):
        fail(f"{w}: spec.selector selects nothing")
    eps = spec.get("endpoints")
    if not isinstance(eps, list) or not eps:
        fail(f"{w}: spec.endpoints must be a non-empty list")
        return
    for i, ep in enumerate(eps):
        ew = f"{w}.spec.endpoints[{i}]"
        expect_keys(ep, {"port", "targetPort", "path", "scheme", "interval", "scrapeTimeout",
                         "honorLabels", "honorTimestamps", "relabelings", "metricRelabelings",
                         "tlsConfig", "bearerTokenSecret", "authorization", "params",
                         "followRedirects", "enableHttp2", "filterRunning"}, ew)
        if not isinstance(ep.get("port"), str) or not ep.get("port"):
            fail(f"{ew}: port must name a Service port")
        for k in ("interval", "scrapeTimeout"):
            if k in ep and not DURATION.match(str(ep[k])):
                fail(f"{ew}: {k} {ep[k]!r} is not a Prometheus duration")
        if "path" in ep and not str(ep["path"]).startswith("/"):
            fail(f"{ew}: path must start with /")


def check_prometheusrule(d: dict) -> None:
    w = kn(d)
    expect_keys(d, {"apiVersion", "kind", "metadata", "spec"}, w)
    groups = (d.get("spec") or {}).get("groups")
    if not isinstance(groups, list) or not groups:
        fail(f"{w}: spec.groups must be a non-empty list")
        return
    names = set()
    for g in groups:
        gw = f"{w} group {g.get('name')!r}"
        expect_keys(g, {"name", "interval", "rules", "limit", "partial_response_strategy",
                        "query_offset", "labels"}, gw)
        rules = g.get("rules")
        if not isinstance(rules, list) or not rules:
            fail(f"{gw}: rules must be a non-empty list")
            continue
        for r in rules:
            rw = f"{gw} rule {r.get('alert') or r.get('record')!r}"
            expect_keys(r, {"alert", "record", "expr", "for", "keep_firing_for", "labels",
                            "annotations"}, rw)
            if ("alert" in r) == ("record" in r):
                fail(f"{rw}: needs exactly one of alert / record")
            name = r.get("alert") or r.get("record")
            if r.get("alert"):
                if name in names:
                    fail(f"{rw}: duplicate alert name")
                names.add(name)
                if not (r.get("annotations") or {}).get("summary"):
                    fail(f"{rw}: annotations.summary missing")
                sev = (r.get("labels") or {}).get("severity")
                if sev not in {"info", "warning", "critical"}:
                    fail(f"{rw}: labels.severity {sev!r} not info|warning|critical")
            if "for" in r and not DURATION.match(str(r["for"])):
                fail(f"{rw}: for {r['for']!r} is not a Prometheus duration")
            for k in ("labels", "annotations"):
                for lk, lv in (r.get(k) or {}).items():
                    if not isinstance(lv, str):
                        fail(f"{rw}: {k}.{lk} must be a string")
            if not isinstance(r.get("expr"), str) or not r["expr"].strip():
                fail(f"{rw}: expr missing")
            else:
                check_promql(r["expr"], rw)
    ok(f"{w}: {sum(len(g.get('rules') or []) for g in groups)} rule(s) checked")


def cmd_crds(files: list[str]) -> int:
    for path in files:
        for d in load_all(path):
            key = (d.get("apiVersion"), d.get("kind"))
            if key not in CRD_KINDS:
                fail(f"{path}: {kn(d)} is not a CRD kind this script knows")
                continue
            check_metadata(d)
            if d["kind"] == "ServiceMonitor":
                check_servicemonitor(d)
                ok(f"{kn(d)}: structure checked")
            else:
                check_prometheusrule(d)
    return finish()


# ---- cross-object references of one overlay ----------------------------------------------------

def selector_matches(sel: dict | None, labels: dict) -> bool:
    if not sel:
        return False
    ml = sel.get("matchLabels", sel if "matchExpressions" not in sel else {})
    return all(labels.get(k) == v for k, v in ml.items()) and not sel.get("matchExpressions")


def adapter_metric_names(path: str) -> set[str]:
    with open(path) as f:
        values = yaml.safe_load(f)
    out = set()
    for r in (values.get("rules") or {}).get("custom") or []:
        out.add((r.get("name") or {}).get("as") or r.get("seriesQuery", "").split("{")[0])
    return out


def cmd_refs(rendered: str, adapter_path: str) -> int:
    docs = load_all(rendered)
    by_kind: dict[str, list[dict]] = {}
    for d in docs:
        by_kind.setdefault(d["kind"], []).append(d)
    deps = by_kind.get("Deployment", [])
    if len(deps) != 1:
        fail(f"{rendered}: expected one Deployment, found {len(deps)}")
        return finish()
    dep = deps[0]
    tmpl = dep["spec"]["template"]
    pod_labels = tmpl["metadata"]["labels"]
    if not selector_matches(dep["spec"]["selector"], pod_labels):
        fail("Deployment selector does not match its pod template labels")
    pod = tmpl["spec"]
    c = pod["containers"][0]
    ports = {p["name"]: p["containerPort"] for p in c.get("ports", [])}
    port_numbers = set(ports.values())
    cms = {d["metadata"]["name"]: d for d in by_kind.get("ConfigMap", [])}

    # ConfigMap / env
    env: dict[str, str] = {}
    for ef in c.get("envFrom", []):
        ref = (ef.get("configMapRef") or {}).get("name")
        if ref not in cms:
            fail(f"envFrom configMapRef {ref!r} is not in the render")
            continue
        env.update(cms[ref].get("data") or {})
    for k in env:
        if k not in SERVER_ENV:
            fail(f"ConfigMap key {k!r} is not a setting the server reads")
    for k, v in env.items():
        if k.endswith(("_BYTES", "_SIZE", "_MS", "_CAPACITY", "_S")) and not str(v).isdigit():
            fail(f"ConfigMap {k}={v!r} must be a non-negative integer")
    if env.get("BEVVLM_DEVICE") not in {"cpu", "cuda"}:
        fail(f"BEVVLM_DEVICE={env.get('BEVVLM_DEVICE')!r} must be cpu or cuda")
    if env.get("BEVVLM_LOG_FORMAT", "human") not in {"human", "json"}:
        fail("BEVVLM_LOG_FORMAT must be human or json")
    for k in ("BEVVLM_GRPC_ADDR", "BEVVLM_METRICS_ADDR"):
        if k in env:
            p = int(env[k].rsplit(":", 1)[1])
            if p not in port_numbers:
                fail(f"{k}={env[k]} listens on a port the container does not declare")

    # probes
    for probe in ("startupProbe", "readinessProbe", "livenessProbe"):
        pr = c.get(probe)
        if not pr:
            fail(f"container has no {probe}")
            continue
        if "grpc" in pr:
            if pr["grpc"]["port"] not in port_numbers:
                fail(f"{probe} gRPC port {pr['grpc']['port']} is not a container port")
            svc = pr["grpc"].get("service", "")
            if svc not in {"", "bevvlm.v1.Planner"}:
                fail(f"{probe} gRPC service {svc!r}: the server reports '' and 'bevvlm.v1.Planner'")
        elif "tcpSocket" in pr:
            p = pr["tcpSocket"]["port"]
            if (p not in ports) if isinstance(p, str) else (p not in port_numbers):
                fail(f"{probe} tcpSocket port {p!r} is not a container port")
            note(f"{probe} is a TCP probe (TLS on: kubelet gRPC probes speak plaintext only)")
        else:
            fail(f"{probe} is neither gRPC nor TCP")
    st = c.get("startupProbe", {})
    if st.get("failureThreshold", 3) * st.get("periodSeconds", 10) < 300:
        fail("startupProbe allows less than 5 minutes for model load")

    # shutdown budget
    pre = (c.get("lifecycle") or {}).get("preStop") or {}
    pre_s = 0
    if "sleep" in pre:
        pre_s = int(pre["sleep"]["seconds"])
    elif "exec" in pre:
        cmd = pre["exec"]["command"]
        if cmd[0] in {"/bin/sleep", "sleep", "/usr/bin/sleep"}:
            pre_s = int(cmd[1])
    if not pre_s:
        fail("no preStop sleep: endpoints may still route to a draining pod")
    drain = int(env.get("BEVVLM_DRAIN_TIMEOUT_S", 20))
    grace = int(pod.get("terminationGracePeriodSeconds", 30))
    if grace < pre_s + drain:
        fail(f"terminationGracePeriodSeconds {grace} < preStop {pre_s} + drain {drain}")
    lv = c.get("livenessProbe", {})
    if lv.get("failureThreshold", 3) * lv.get("periodSeconds", 10) <= drain:
        fail("livenessProbe could kill a pod mid-drain (failureThreshold x period <= drain timeout)")

    # security
    sc = c.get("securityContext") or {}
    psc = pod.get("securityContext") or {}
    if not (sc.get("runAsNonRoot") or psc.get("runAsNonRoot")):
        fail("container may run as root")
    if not sc.get("readOnlyRootFilesystem"):
        fail("root filesystem is writable")
    if "ALL" not in ((sc.get("capabilities") or {}).get("drop") or []):
        fail("capabilities are not dropped")
    if sc.get("allowPrivilegeEscalation") is not False:
        fail("allowPrivilegeEscalation is not false")
    if psc.get("runAsUser", sc.get("runAsUser")) != 10001:
        fail("pod does not run as the image's uid 10001")

    # resources / GPU
    res = c.get("resources") or {}
    if not res.get("requests") or not res.get("limits"):
        fail("container needs resource requests and limits")
    gpu = (res.get("limits") or {}).get("nvidia.com/gpu")
    image = c["image"]
    if env.get("BEVVLM_DEVICE") == "cuda":
        if not gpu:
            fail("BEVVLM_DEVICE=cuda without a nvidia.com/gpu limit")
        if not image.endswith("-cuda"):
            fail(f"BEVVLM_DEVICE=cuda with a non-CUDA image {image}")
    elif gpu or image.endswith("-cuda"):
        fail("GPU resources or a -cuda image with BEVVLM_DEVICE != cuda")

    # volumes
    mounts = {m["name"] for m in c.get("volumeMounts", [])}
    vols = {v["name"]: v for v in pod.get("volumes", [])}
    for m in mounts - set(vols):
        fail(f"volumeMount {m!r} has no volume")
    for name, v in vols.items():
        if "secret" in v:
            note(f"volume {name!r} needs Secret {v['secret']['secretName']!r} to exist "
                 f"(created outside kustomize)")
    if env.get("BEVVLM_TLS_CERT") and not any("secret" in v for v in vols.values()):
        fail("TLS settings without a mounted Secret")

    # Services
    svcs = {d["metadata"]["name"]: d for d in by_kind.get("Service", [])}
    if not any(s["spec"].get("clusterIP") == "None" for s in svcs.values()):
        fail("no headless Service (clusterIP: None) for client-side gRPC balancing")
    for name, s in svcs.items():
        if not selector_matches({"matchLabels": s["spec"].get("selector", {})}, pod_labels):
            fail(f"Service/{name} selector does not match the pods")
        for p in s["spec"]["ports"]:
            tp = p.get("targetPort", p["port"])
            if (tp not in ports) if isinstance(tp, str) else (tp not in port_numbers):
                fail(f"Service/{name} targetPort {tp!r} is not a container port")

    # ServiceMonitor -> Service port
    for sm in by_kind.get("ServiceMonitor", []):
        targets = [s for s in svcs.values()
                   if selector_matches(sm["spec"]["selector"], s["metadata"].get("labels", {}))]
        if not targets:
            fail(f"{kn(sm)} selects no Service")
        if len(targets) > 1:
            fail(f"{kn(sm)} selects {len(targets)} Services: pods would be scraped twice")
        for ep in sm["spec"]["endpoints"]:
            for s in targets:
                if ep["port"] not in {p.get("name") for p in s["spec"]["ports"]}:
                    fail(f"{kn(sm)} endpoint port {ep['port']!r} not on Service/{s['metadata']['name']}")

    # PDB, NetworkPolicy, HPA
    for pdb in by_kind.get("PodDisruptionBudget", []):
        if not selector_matches(pdb["spec"]["selector"], pod_labels):
            fail(f"{kn(pdb)} selector does not match the pods")
    for np in by_kind.get("NetworkPolicy", []):
        if not selector_matches(np["spec"]["podSelector"], pod_labels):
            fail(f"{kn(np)} podSelector does not match the pods")
        allowed = {p["port"] for r in np["spec"].get("ingress", []) for p in r.get("ports", [])}
        for p in allowed:
            if p not in port_numbers and p not in ports:
                fail(f"{kn(np)} allows port {p} the container does not serve")
        for needed in port_numbers:
            if needed not in allowed:
                fail(f"{kn(np)} blocks container port {needed}")
    hpas = by_kind.get("HorizontalPodAutoscaler", [])
    adapter_names = adapter_metric_names(adapter_path)
    for h in hpas:
        ref = h["spec"]["scaleTargetRef"]
        if (ref["kind"], ref["name"]) != ("Deployment", dep["metadata"]["name"]):
            fail(f"{kn(h)} targets {ref['kind']}/{ref['name']}, not the Deployment")
        if h["spec"]["minReplicas"] > h["spec"]["maxReplicas"]:
            fail(f"{kn(h)} minReplicas > maxReplicas")
        for m in h["spec"].get("metrics", []):
            if m["type"] == "Pods":
                mn = m["pods"]["metric"]["name"]
                if mn not in adapter_names:
                    fail(f"{kn(h)} Pods metric {mn!r} is not exposed by {adapter_path}")
                if mn not in KNOWN_METRICS:
                    fail(f"{kn(h)} Pods metric {mn!r} is not a server metric")
    if "replicas" in dep["spec"] and hpas:
        fail("Deployment sets replicas while an HPA owns the count (every apply would reset it)")
    ok(f"{rendered}: cross-object references consistent "
       f"({', '.join(f'{len(v)} {k}' for k, v in sorted(by_kind.items()))})")
    return finish()


# ---- adapter / dashboard / rules file ----------------------------------------------------------

def cmd_adapter(path: str) -> int:
    with open(path) as f:
        values = yaml.safe_load(f)
    custom = (values.get("rules") or {}).get("custom")
    if not isinstance(custom, list) or not custom:
        fail(f"{path}: rules.custom must be a non-empty list")
        return finish()
    for i, r in enumerate(custom):
        w = f"{path} rules.custom[{i}]"
        expect_keys(r, {"seriesQuery", "seriesFilters", "resources", "name", "metricsQuery"}, w)
        for k in ("seriesQuery", "resources", "metricsQuery"):
            if k not in r:
                fail(f"{w}: {k} missing")
        ov = (r.get("resources") or {}).get("overrides") or {}
        if {(v or {}).get("resource") for v in ov.values()} != {"namespace", "pod"}:
            fail(f"{w}: a Pods metric needs namespace and pod resource overrides")
        check_promql(r.get("seriesQuery", ""), f"{w}.seriesQuery")
        mq = r.get("metricsQuery", "")
        for ph in ("<<.Series>>", "<<.LabelMatchers>>", "<<.GroupBy>>"):
            if ph not in mq:
                fail(f"{w}: metricsQuery lacks {ph}")
        series = r.get("seriesQuery", "").split("{")[0]
        mq = (mq.replace("<<.Series>>", series)
                .replace("<<.LabelMatchers>>", 'namespace="bevvlm",pod=~"a|b"')
                .replace("<<.GroupBy>>", "pod"))
        check_promql(mq, f"{w}.metricsQuery")
    ok(f"{path}: {len(custom)} adapter rule(s) checked")
    return finish()


def cmd_dashboard(path: str) -> int:
    with open(path) as f:
        dash = json.load(f)
    for k in ("uid", "title", "panels", "schemaVersion", "templating"):
        if k not in dash:
            fail(f"{path}: top-level {k!r} missing")
    ids, exprs = set(), 0
    boxes = []
    for p in dash.get("panels", []):
        w = f"{path} panel {p.get('id')} {p.get('title')!r}"
        if p.get("id") in ids:
            fail(f"{w}: duplicate panel id")
        ids.add(p.get("id"))
        g = p.get("gridPos") or {}
        if not all(isinstance(g.get(k), int) for k in "hwxy") or g["x"] + g["w"] > 24:
            fail(f"{w}: bad gridPos {g}")
            continue
        for (bx, by, bw, bh, bt) in boxes:
            if g["x"] < bx + bw and bx < g["x"] + g["w"] and g["y"] < by + bh and by < g["y"] + g["h"]:
                fail(f"{w}: overlaps panel {bt!r}")
        boxes.append((g["x"], g["y"], g["w"], g["h"], p.get("title")))
        if p.get("type") == "row":
            continue
        targets = p.get("targets") or []
        if not targets:
            fail(f"{w}: no queries")
        for t in targets:
            if not t.get("expr"):
                fail(f"{w}: target {t.get('refId')} has no expr")
                continue
            exprs += 1
            check_promql(grafana_expr(t["expr"]), w)
    for v in (dash.get("templating") or {}).get("list", []):
        q = v.get("query")
        if v.get("type") == "query":
            q = q.get("query") if isinstance(q, dict) else q
            m = re.fullmatch(r"label_values\((.*),\s*([A-Za-z_]+)\)", q or "")
            if not m:
                fail(f"{path}: variable {v.get('name')}: unexpected query {q!r}")
            else:
                check_promql(grafana_expr(m.group(1)), f"{path} variable {v.get('name')}")
    ok(f"{path}: {len(ids)} panels, {exprs} queries parsed and checked against the metric contract")
    return finish()


def cmd_rules_file(path: str, out: str) -> int:
    docs = load_all(path)
    with open(out, "w") as f:
        yaml.safe_dump({"groups": [g for d in docs for g in d["spec"]["groups"]]}, f, sort_keys=False)
    return 0


def main(argv: list[str]) -> int:
    if not argv:
        print(__doc__)
        return 2
    cmd, args = argv[0], argv[1:]
    table = {"split": cmd_split, "refs": cmd_refs, "adapter": cmd_adapter,
             "dashboard": cmd_dashboard, "rules-file": cmd_rules_file}
    if cmd == "crds":
        return cmd_crds(args)
    if cmd not in table:
        print(__doc__)
        return 2
    return table[cmd](*args)


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
