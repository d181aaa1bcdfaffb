#!/usr/bin/env bash
# microswim's estimator steps against what a lab would write instead, in one run on this
# machine: a FilterPy EKF step and a SciPy SDC step (CARE + expm) of the same swimmer model
# (benches/compare/peers.py), and microswim's criterion medians of `ekf_nocal_step` (EKF,
# no calibration states, as the FilterPy filter) and `sdc_care_step` (SDC with the CARE solved
# every frame, as the SciPy step). Prints each median and the ratios.
#
#   bash benches/compare/run.sh            # installs numpy, scipy, filterpy into .venv
#
# Env: MICROSWIM_VENV (default .venv), COMPARE_REPORT_DIR (default target/compare).
set -euo pipefail

ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)"
VENV="${MICROSWIM_VENV:-$ROOT/.venv}"
OUT="${COMPARE_REPORT_DIR:-$ROOT/target/compare}"
RUN="$ROOT/tests/data/circle_default.ultrasound.csv"
mkdir -p "$OUT"

[[ -x "$VENV/bin/python" ]] || python3 -m venv "$VENV"
"$VENV/bin/python" -c "import numpy, scipy, filterpy" 2>/dev/null \
  || "$VENV/bin/pip" install --quiet numpy scipy filterpy

echo "[compare] Python peers (benches/compare/peers.py) on $(basename "$RUN")"
"$VENV/bin/python" "$ROOT/benches/compare/peers.py" "$RUN" > "$OUT/peers.json"
cat "$OUT/peers.json"

echo "[compare] microswim (cargo bench --bench core)"
(cd "$ROOT" && cargo bench --bench core -- 'ekf_nocal_step|sdc_care_step') 2>&1 | tee "$OUT/criterion.txt" \
  | grep -E "^(ekf_nocal_step|sdc_care_step)|time:" || true

"$VENV/bin/python" - "$OUT/peers.json" "$OUT/criterion.txt" <<'PY'
import json, re, sys
peers = json.load(open(sys.argv[1]))
text = open(sys.argv[2]).read()
unit = {"ns": 1e-3, "µs": 1.0, "us": 1.0, "ms": 1e3}
ours = {}
for name in ("ekf_nocal_step", "sdc_care_step"):
    m = re.search(name + r"\s+time:\s+\[\S+ \S+ (\S+) (\S+) \S+ \S+\]", text)
    if not m:
        sys.exit(f"no criterion median for {name}")
    ours[name] = float(m.group(1)) * unit[m.group(2)]
for peer, mine in (("filterpy_ekf_step", "ekf_nocal_step"), ("scipy_sdc_step", "sdc_care_step")):
    p = peers[peer]["median_us"]
    print(f"[compare] {peer} {p:.1f} µs  vs  microswim {mine} {ours[mine]:.2f} µs: {p / ours[mine]:.0f}x")
PY
