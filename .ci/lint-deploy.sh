#!/usr/bin/env bash
# Lint and validate everything around the service: Dockerfile, Kubernetes manifests, example config,
# Prometheus config/rules (+ rule unit tests), the Grafana dashboard, the OpenAPI document and the
# shell scripts.
# Runs every check, then exits non-zero if any failed. Needs the tools from .ci/tools.sh (it runs
# that first when they are missing). Offline; takes a few seconds.
#
#   bash .ci/lint-deploy.sh
set -euo pipefail

ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
VENV="${MICROSWIM_VENV:-$ROOT/.venv}"
# Kubernetes versions whose schemas the manifests must satisfy (oldest supported + newest bundled).
KUBE_VERSIONS="${MICROSWIM_KUBE_VERSIONS:-1.29.0 1.37.0}"
cd "$ROOT"

if [[ ! -x "$VENV/bin/hadolint" || ! -x "$VENV/bin/kubernetes-validate" ]] || ! command -v promtool >/dev/null; then
  echo "[lint-deploy] tools missing; running .ci/tools.sh"
  bash "$ROOT/.ci/tools.sh"
fi
PY="$VENV/bin/python"

passed=0 failed=0 failures=()
TMP="$(mktemp -d)"
trap 'rm -rf "$TMP"' EXIT

check() {  # check NAME CMD...
  local name="$1"; shift
  printf '\n[lint-deploy] === %s\n' "$name"
  local t=$SECONDS
  if "$@"; then
    passed=$((passed + 1)); printf '[lint-deploy] PASS %s (%ds)\n' "$name" "$((SECONDS - t))"
  else
    failed=$((failed + 1)); failures+=("$name"); printf '[lint-deploy] FAIL %s\n' "$name"
  fi
}
skip() { printf '\n[lint-deploy] === %s\n[lint-deploy] SKIP %s: %s\n' "$1" "$1" "$2"; }

# ---- Dockerfile -------------------------------------------------------------------------------
check "hadolint Dockerfile" "$VENV/bin/hadolint" --no-color --failure-threshold warning Dockerfile

# ---- Kubernetes -------------------------------------------------------------------------------
# Complete manifests, each validated alone: the base and the ha overlay's own objects (not its
# patches, which are fragments until kustomize applies them).
mapfile -t MANIFESTS < <(find deploy/k8s/base -name '*.yaml' ! -name 'kustomization.yaml' | sort)
mapfile -t HA_OWN < <(sed -n 's|^  - \([a-z-]*\.yaml\)$|deploy/k8s/overlays/ha/\1|p' deploy/k8s/overlays/ha/kustomization.yaml | grep -v '/remove-\|/ingress-to-\|/config-ha')
k8s_files() {
  local v rc=0
  for v in $KUBE_VERSIONS; do
    echo "kubernetes-validate --strict -k $v ${MANIFESTS[*]} ${HA_OWN[*]}"
    "$VENV/bin/kubernetes-validate" --strict --quiet -k "$v" "${MANIFESTS[@]}" "${HA_OWN[@]}" || rc=1
  done
  return $rc
}
check "kubernetes-validate --strict (each manifest)" k8s_files

k8s_kustomize() { # DIR: render it and validate the result
  local v rc=0 dir=$1
  kubectl kustomize "$dir" >"$TMP/rendered.yaml" || return 1
  echo "kustomize $dir rendered $(grep -c '^kind:' "$TMP/rendered.yaml") objects"
  for v in $KUBE_VERSIONS; do
    "$VENV/bin/kubernetes-validate" --strict --quiet -k "$v" "$TMP/rendered.yaml" || rc=1
  done
  return $rc
}
k8s_base_complete() {
  # Every manifest file of the base is listed in its kustomization.yaml (no forgotten resource).
  kubectl kustomize deploy/k8s/base >"$TMP/base.yaml" || return 1
  local n_docs
  n_docs=$(grep -c '^kind:' "$TMP/base.yaml")
  echo "base: $n_docs objects from ${#MANIFESTS[@]} manifest files"
  [[ $n_docs -eq ${#MANIFESTS[@]} ]]
}
if command -v kubectl >/dev/null; then
  check "kustomize deploy/k8s/base lists every manifest" k8s_base_complete
  for overlay in deploy/k8s deploy/k8s/overlays/single deploy/k8s/overlays/ha; do
    check "kubectl kustomize $overlay | kubernetes-validate --strict" k8s_kustomize "$overlay"
  done
else
  skip "kubectl kustomize deploy/k8s" "kubectl not installed (manifests were validated one by one above)"
fi

nginx_same_location() {
  # The cluster proxy's location block is deploy/nginx/microswim.conf's (indentation aside).
  "$PY" - <<'EOF'
import re, sys, yaml
def block(text):
    m = re.search(r"location / \{(.*?)\n\s*\}", text, re.S)
    return [l.strip() for l in m.group(1).splitlines() if l.strip() and not l.strip().startswith("#")]
local = block(open("deploy/nginx/microswim.conf").read())
cm = yaml.safe_load(open("deploy/k8s/overlays/ha/proxy-config.yaml"))
cluster = block(cm["data"]["default.conf"])
if local != cluster:
    sys.exit(f"location / differs:\n  deploy/nginx: {local}\n  cluster:      {cluster}")
print(f"location / of deploy/nginx/microswim.conf and the cluster proxy: {len(local)} directives, the same")
EOF
}
check "nginx location block: deploy/nginx vs overlays/ha" nginx_same_location

if command -v yamllint >/dev/null; then
  check "yamllint deploy/" yamllint -s -d '{extends: relaxed, rules: {line-length: disable}}' deploy/
else
  skip "yamllint deploy/" "yamllint not installed"
fi

# ---- config -----------------------------------------------------------------------------------
config_keys() {
  "$PY" - <<'EOF'
import re, sys, tomllib, yaml
example = tomllib.load(open("deploy/config.example.toml", "rb"))
# Keys without a default value (unset) are documented as comments: `# key = value`.
example.update({k: None for k in re.findall(r"^# ?([a-z_]+) = ", open("deploy/config.example.toml").read(), re.M)})
cm = yaml.safe_load(open("deploy/k8s/base/configmap.yaml"))
k8s = tomllib.loads(cm["data"]["config.toml"])
print(f"config.example.toml: {len(example)} keys: {', '.join(example)}")
unknown = sorted(set(k8s) - set(example))
if unknown:
    sys.exit(f"configmap config.toml has keys missing from config.example.toml: {unknown}")
print(f"configmap config.toml: {len(k8s)} keys, all documented")
# The fallback session cap in the alert rule must match the ConfigMap.
rules = open("deploy/prometheus/alerts.yml").read()
m = re.search(r"microswim_sessions_active > 0\.9 \* (\d+)", rules)
if not m or int(m.group(1)) != k8s.get("max_sessions"):
    sys.exit(f"alerts.yml fallback cap {m and m.group(1)} != configmap max_sessions {k8s.get('max_sessions')}")
print(f"alerts.yml fallback session cap matches max_sessions = {k8s['max_sessions']}")
EOF
}
check "config keys (example vs ConfigMap vs alert cap)" config_keys

# ---- Prometheus -------------------------------------------------------------------------------
check "promtool check config deploy/prometheus/prometheus.yml" promtool check config deploy/prometheus/prometheus.yml

# Debian's Prometheus is built without Kubernetes service discovery, so its promtool rejects
# kubernetes_sd_configs. When that happens, check a copy with the SD block replaced by a static
# target: everything else (relabelling, rule files) is still validated.
prom_k8s() {
  local f=deploy/prometheus/prometheus-kubernetes.yml
  if promtool check config "$f" >"$TMP/pk.out" 2>&1; then cat "$TMP/pk.out"; return 0; fi
  if ! grep -q 'field kubernetes_sd_configs not found' "$TMP/pk.out"; then cat "$TMP/pk.out"; return 1; fi
  echo "note: this promtool has no Kubernetes SD; checking $f with kubernetes_sd_configs -> static_configs"
  "$PY" - "$f" "deploy/prometheus/.prometheus-kubernetes.check.yml" <<'EOF'
import sys, yaml
d = yaml.safe_load(open(sys.argv[1]))
for sc in d["scrape_configs"]:
    if sc.pop("kubernetes_sd_configs", None) is not None:
        sc["static_configs"] = [{"targets": ["127.0.0.1:8080"]}]
yaml.safe_dump(d, open(sys.argv[2], "w"))
EOF
  local rc=0
  promtool check config deploy/prometheus/.prometheus-kubernetes.check.yml || rc=1
  rm -f deploy/prometheus/.prometheus-kubernetes.check.yml
  return $rc
}
check "promtool check config deploy/prometheus/prometheus-kubernetes.yml" prom_k8s
check "promtool check rules deploy/prometheus/alerts.yml" promtool check rules deploy/prometheus/alerts.yml
check "promtool test rules deploy/prometheus/alerts_test.yml" promtool test rules deploy/prometheus/alerts_test.yml

# ---- Grafana ----------------------------------------------------------------------------------
# Types: every dashboard satisfies @grafana/schema's Dashboard (tsc; npm packages cached).
check "grafana-check.sh deploy/grafana (@grafana/schema + tsc)" bash "$ROOT/.ci/grafana-check.sh"

# Drift: every metric a dashboard queries is exported by src/metrics.rs (or the process
# collector it registers), every microswim_* metric there is on a dashboard, panel ids are
# unique, and every query is valid PromQL (promtool, with the Grafana variables filled in).
grafana_metrics() {
  local rc=0
  "$PY" - "$TMP/grafana-rules.json" deploy/grafana/*.json <<'EOF' || rc=1
import json, re, sys
out, files = sys.argv[1], sys.argv[2:]
src = open("src/metrics.rs").read()
exported = set(re.findall(r'"(microswim_[a-z0-9_]+)"', src))
if "ProcessCollector" in src:  # what the prometheus crate's process collector exports (Linux)
    exported |= {"process_cpu_seconds_total", "process_open_fds", "process_max_fds",
                 "process_virtual_memory_bytes", "process_resident_memory_bytes",
                 "process_start_time_seconds", "process_threads"}
fill = [("$__rate_interval", "5m"), ("$__range", "1h"), ("$__interval", "1m"),
        ("$job", ".*"), ("$instance", ".*")]
rules, queried, bad = [], set(), []
for f in files:
    d = json.load(open(f))
    panels = [p for top in d["panels"] for p in [top, *top.get("panels", [])]]
    ids = [p["id"] for p in panels]
    if len(ids) != len(set(ids)):
        bad.append(f"{f}: duplicate panel ids {sorted(i for i in set(ids) if ids.count(i) > 1)}")
    exprs = [(p["title"], t["expr"]) for p in panels for t in p.get("targets", [])]
    exprs += [(f"variable {v['name']}", v["query"]["query"]) for v in d["templating"]["list"]
              if v.get("type") == "query"]
    for where, e in exprs:
        for name in re.findall(r"\b((?:microswim|process)_[a-z0-9_]+)", e):
            base = re.sub(r"_(bucket|sum|count)$", "", name)
            if name not in exported and base not in exported:
                bad.append(f"{f}: {where}: {name} is not exported by src/metrics.rs")
            queried.add(name if name in exported else base)
        if not e.startswith("label_values("):
            for k, v in fill:
                e = e.replace(k, v)
            rules.append({"record": f"grafana:query_{len(rules)}", "expr": e})
    print(f"{f}: {len(panels)} panels, {len(exprs)} queries")
missing = sorted(n for n in exported - queried if n.startswith("microswim_"))
if missing:
    bad.append(f"metrics in src/metrics.rs on no dashboard: {', '.join(missing)}")
json.dump({"groups": [{"name": "grafana", "rules": rules}]}, open(out, "w"))
print(f"{len(queried)} metric names queried; {len(exported)} exported")
if bad:
    sys.exit("\n".join(bad))
EOF
  promtool check rules "$TMP/grafana-rules.json" || rc=1
  return $rc
}
check "grafana: queried metrics exist in src/metrics.rs, PromQL parses" grafana_metrics

# ---- OpenAPI ----------------------------------------------------------------------------------
# MICROSWIM_OPENAPI: another path, e.g. a document dumped from a running server with
#   curl -s http://127.0.0.1:8080/openapi.json > /tmp/openapi.json
OPENAPI="${MICROSWIM_OPENAPI:-openapi/openapi.json}"
if [[ -f "$OPENAPI" ]]; then
  check "openapi-spec-validator $OPENAPI" "$VENV/bin/openapi-spec-validator" "$OPENAPI"
else
  skip "openapi-spec-validator $OPENAPI" "$OPENAPI does not exist yet"
fi

# ---- shell scripts ----------------------------------------------------------------------------
mapfile -t SCRIPTS < <(ls .ci/*.sh deploy/*.sh benches/compare/*.sh 2>/dev/null)
shell_syntax() { local s rc=0; for s in "${SCRIPTS[@]}"; do bash -n "$s" || rc=1; done; return $rc; }
check "bash -n ${SCRIPTS[*]}" shell_syntax
if command -v shellcheck >/dev/null; then
  check "shellcheck ${SCRIPTS[*]}" shellcheck "${SCRIPTS[@]}"
else
  skip "shellcheck" "shellcheck not installed"
fi

echo
if ((failed)); then
  printf '[lint-deploy] failed checks:\n'; printf '  - %s\n' "${failures[@]}"
fi
echo "lint-deploy: $passed passed, $failed failed"
((failed == 0))
