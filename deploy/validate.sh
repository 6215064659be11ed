#!/usr/bin/env bash
# Offline validation of deploy/ (used by CI; needs kubectl and python3 >= 3.9, no cluster).
#
#   deploy/validate.sh
#
# For each kustomization (overlays/cpu, overlays/gpu, overlays/cpu + components/tls,
# prometheus): render with `kubectl kustomize`, validate the core Kubernetes objects with
# kubernetes-validate --strict against the oldest and newest supported Kubernetes versions,
# check the operator CRDs it has no schemas for (ServiceMonitor, PrometheusRule) with
# deploy/validate.py, and check cross-object references. Then parse the Grafana dashboard,
# the alert rules and the Prometheus Adapter rules, parse every PromQL expression, and check
# the metric names against the server's metric contract.
#
# The pinned Python tools are installed on first use into a virtualenv outside the repo
# ($BEVVLM_VALIDATE_VENV, default ~/.cache/bevvlm/validate-venv).
set -euo pipefail

KUBERNETES_VALIDATE_VERSION=1.37.0
PROMQL_PARSER_VERSION=0.12.0
PYYAML_VERSION=6.0.4
# Oldest supported (native gRPC probes are GA from 1.27) and newest bundled schemas.
K8S_VERSIONS=(1.27.0 1.37.0)

ROOT=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cd "$ROOT"
VENV=${BEVVLM_VALIDATE_VENV:-${XDG_CACHE_HOME:-$HOME/.cache}/bevvlm/validate-venv}
TMP=$(mktemp -d)
trap 'rm -rf "$TMP"' EXIT

failures=0
section() { printf '\n== %s\n' "$*"; }
failed() { echo "FAIL  $*"; failures=$((failures + 1)); }

# ---- tools ---------------------------------------------------------------------------------
section "tools"
if ! command -v kubectl >/dev/null; then
  echo "FAIL  kubectl not found (needed for 'kubectl kustomize')"; exit 1
fi
kubectl version --client 2>/dev/null | sed 's/^/      /'

have_pinned() {
  [ -x "$VENV/bin/python" ] && "$VENV/bin/python" - "$KUBERNETES_VALIDATE_VERSION" "$PROMQL_PARSER_VERSION" <<'PY' 2>/dev/null
import sys
from importlib.metadata import version
sys.exit(0 if (version("kubernetes-validate"), version("promql-parser")) == tuple(sys.argv[1:3]) else 1)
PY
}
if ! have_pinned; then
  echo "      installing kubernetes-validate==$KUBERNETES_VALIDATE_VERSION promql-parser==$PROMQL_PARSER_VERSION into $VENV"
  python3 -m venv "$VENV"
  "$VENV/bin/python" -m pip install --quiet --disable-pip-version-check \
    "kubernetes-validate==$KUBERNETES_VALIDATE_VERSION" \
    "promql-parser==$PROMQL_PARSER_VERSION" \
    "PyYAML==$PYYAML_VERSION"
fi
PY="$VENV/bin/python"
KV="$VENV/bin/kubernetes-validate"
echo "      kubernetes-validate $("$KV" --version), promql-parser $("$PY" -c 'from importlib.metadata import version; print(version("promql-parser"))')"

# ---- kustomizations ------------------------------------------------------------------------
# The TLS component is not in an overlay by default: render it on top of overlays/cpu.
TLS_DIR="$TMP/overlay-cpu-tls"
mkdir -p "$TLS_DIR"
cat >"$TLS_DIR/kustomization.yaml" <<YAML
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - $(realpath --relative-to="$TLS_DIR" deploy/overlays/cpu)
components:
  - $(realpath --relative-to="$TLS_DIR" deploy/components/tls)
YAML

validate_render() { # name dir is_app
  local name=$1 dir=$2 is_app=$3 out="$TMP/$1"
  section "kustomize: $name"
  if ! kubectl kustomize "$dir" >"$out.yaml"; then failed "$name: kubectl kustomize"; return; fi
  "$PY" deploy/validate.py split "$out.yaml" "$out.core.yaml" "$out.crds.yaml" || { failed "$name: split"; return; }
  if [ -s "$out.core.yaml" ] && grep -q '^kind:' "$out.core.yaml"; then
    # One run per version: kubernetes-validate reads `-` (stdin) only once per invocation.
    local v rc
    for v in "${K8S_VERSIONS[@]}"; do
      rc=0
      "$KV" --strict -k "$v" - <"$out.core.yaml" >"$out.kv.txt" 2>&1 || rc=$?
      sed 's/^/      /' "$out.kv.txt"
      [ "$rc" -eq 0 ] || failed "$name: kubernetes-validate -k $v exited $rc"
      # A missing schema is only a WARN for kubernetes-validate; for a core kind it is an error.
      if grep -q '^WARN' "$out.kv.txt"; then failed "$name: kubernetes-validate -k $v has no schema for a core object"; fi
    done
  fi
  if grep -q '^kind:' "$out.crds.yaml"; then
    "$PY" deploy/validate.py crds "$out.crds.yaml" || failed "$name: CRD checks"
  fi
  if [ "$is_app" = yes ]; then
    "$PY" deploy/validate.py refs "$out.yaml" deploy/prometheus/adapter-rules.yaml || failed "$name: reference checks"
  fi
}
validate_render overlay-cpu deploy/overlays/cpu yes
validate_render overlay-gpu deploy/overlays/gpu yes
validate_render overlay-cpu+tls "$TLS_DIR" yes
validate_render prometheus deploy/prometheus no

# ---- monitoring files ----------------------------------------------------------------------
section "grafana dashboard"
if python3 -m json.tool deploy/grafana/bevvlm-dashboard.json >/dev/null; then
  echo "OK    deploy/grafana/bevvlm-dashboard.json is valid JSON (python -m json.tool)"
  "$PY" deploy/validate.py dashboard deploy/grafana/bevvlm-dashboard.json || failed "dashboard checks"
else
  failed "deploy/grafana/bevvlm-dashboard.json is not valid JSON"
fi

section "alert rules"
if "$PY" -c 'import sys, yaml; list(yaml.safe_load_all(open(sys.argv[1])))' deploy/prometheus/alerts.yaml; then
  echo "OK    deploy/prometheus/alerts.yaml parses as YAML (checked above as PrometheusRule)"
  "$PY" deploy/validate.py rules-file deploy/prometheus/alerts.yaml "$TMP/rules.yaml"
  if command -v promtool >/dev/null; then
    promtool check rules "$TMP/rules.yaml" || failed "promtool check rules"
  else
    echo "NOTE  promtool not installed: rules checked with promql-parser only (no 'promtool check rules')"
  fi
else
  failed "deploy/prometheus/alerts.yaml does not parse"
fi

section "prometheus adapter rules"
"$PY" deploy/validate.py adapter deploy/prometheus/adapter-rules.yaml || failed "adapter rules"

section "scripts"
scripts=()
for s in deploy/validate.sh examples/python/gen.sh; do
  [ -f "$s" ] || continue
  scripts+=("$s")
  if bash -n "$s"; then echo "OK    bash -n $s"; else failed "bash -n $s"; fi
done
if command -v shellcheck >/dev/null; then
  if shellcheck "${scripts[@]}"; then echo "OK    shellcheck ${scripts[*]}"; else failed "shellcheck"; fi
else
  echo "NOTE  shellcheck not installed: skipped"
fi

echo
if [ "$failures" -ne 0 ]; then
  echo "deploy/validate.sh: $failures check(s) FAILED"
  exit 1
fi
echo "deploy/validate.sh: all checks passed"
