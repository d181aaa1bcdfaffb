#!/usr/bin/env bash
# Live-server checks (called by .ci/run): boots the release binary on 127.0.0.1 (a free port)
# with a throw-away store, then
#   1. streams a shared/data run through the WebSocket with examples/stream_frames.py;
#   2. runs schemathesis against the server's own /openapi.json (.ci/schemathesis.sh), then the
#      dashboard in headless Chromium (.ci/browser.sh; screenshots in target/browser);
#   3. `promtool check metrics` on /metrics after that traffic: must print nothing;
#   4. SIGTERM: the process must exit 0 within 15 s.
# Env: MICROSWIM_BIN (default target/release/microswim, built if missing), MICROSWIM_VENV,
# MICROSWIM_SHARED (a directory with the golden CSVs in data/; default: the vendored tests/data).
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
BIN="${MICROSWIM_BIN:-$ROOT/target/release/microswim}"
VENV="${MICROSWIM_VENV:-$ROOT/.venv}"
DATA="${MICROSWIM_SHARED:+$MICROSWIM_SHARED/data}"
DATA="${DATA:-$ROOT/tests/data}"
[[ -x "$BIN" ]] || cargo build --release --bin microswim
[[ -x "$VENV/bin/python" ]] || bash "$ROOT/.ci/tools.sh"

WORK="$(mktemp -d)"
LOG="$WORK/server.log"
# Keys required, as in a deployment: a throw-away bootstrap admin key, sent by every client
# below; /metrics also on its own open address. Failed authentications are not limited per
# address here: schemathesis sends bad and missing credentials on purpose, and the default
# limit (30 a minute) would answer everything after them 429.
MICROSWIM_API_KEY="$("$BIN" keys token)"
export MICROSWIM_API_KEY
MICROSWIM_BOOTSTRAP_KEY="$MICROSWIM_API_KEY" MICROSWIM_DB_PATH="$WORK/microswim.db" \
  "$BIN" serve --listen 127.0.0.1:0 --metrics-listen 127.0.0.1:0 --auth required \
  --auth-failures-per-min 1000000 --log-format json --shutdown-grace-secs 5 2>"$LOG" &
PID=$!
cleanup() { kill -9 "$PID" 2>/dev/null || true; rm -rf "$WORK"; }
trap cleanup EXIT

ADDR="" METRICS_ADDR=""
addr_of() { grep "\"message\":\"$1\"" "$LOG" | grep -o '"addr":"127\.0\.0\.1:[0-9]*"' | head -1 | cut -d'"' -f4 || true; }
for _ in $(seq 1 100); do
  ADDR="$(addr_of listening)"
  METRICS_ADDR="$(addr_of "metrics listening (GET /metrics, open)")"
  [[ -n "$ADDR" && -n "$METRICS_ADDR" ]] && break
  sleep 0.1
done
[[ -n "$ADDR" ]] || { echo "[live] server did not start:" >&2; cat "$LOG" >&2; exit 1; }
URL="http://$ADDR"
"$BIN" healthcheck --url "$URL/healthz"
echo "[live] server up at $URL (pid $PID)"

RUN="$DATA/circle_default.ultrasound.csv"
[[ -f "$RUN" ]] || { echo "[live] $RUN not found (tests/data is vendored; see its README)" >&2; exit 1; }
echo "[live] streaming $RUN over the WebSocket"
"$VENV/bin/python" examples/stream_frames.py "$RUN" --url "$URL" --estimator sdc | tail -2

bash "$ROOT/.ci/schemathesis.sh" "$URL"

echo "[live] the dashboard in headless Chromium (playwright-core)"
bash "$ROOT/.ci/browser.sh" "$URL" "$RUN"

echo "[live] authentication: no key 401, the key 200; /metrics admin-only on the main port"
code() { curl -s -o /dev/null -w '%{http_code}' "$@"; }
[[ "$(code "$URL/v1/sessions")" == 401 ]] || { echo "[live] /v1/sessions answered without a key" >&2; exit 1; }
[[ "$(code -H "Authorization: Bearer $MICROSWIM_API_KEY" "$URL/v1/sessions")" == 200 ]] || { echo "[live] the key was refused" >&2; exit 1; }
[[ "$(code "$URL/metrics")" == 401 ]] || { echo "[live] /metrics answered without a key" >&2; exit 1; }
grep -q "$MICROSWIM_API_KEY" "$LOG" && { echo "[live] the key appears in the log" >&2; exit 1; }

echo "[live] promtool check metrics (the open metrics_listen address $METRICS_ADDR)"
curl -fsS "http://$METRICS_ADDR/metrics" >"$WORK/metrics.txt"
grep -q "${MICROSWIM_API_KEY#msk_}" "$WORK/metrics.txt" && { echo "[live] the key appears in the metrics" >&2; exit 1; }
out="$(promtool check metrics <"$WORK/metrics.txt" 2>&1 || true)"
if [[ -n "$out" ]]; then
  echo "[live] promtool: $out" >&2
  exit 1
fi
grep -c '^microswim_' "$WORK/metrics.txt" | sed 's/^/[live] microswim series: /'

echo "[live] SIGTERM → graceful shutdown"
kill -TERM "$PID"
for _ in $(seq 1 150); do
  kill -0 "$PID" 2>/dev/null || break
  sleep 0.1
done
if kill -0 "$PID" 2>/dev/null; then
  echo "[live] server did not exit within 15 s of SIGTERM" >&2
  tail -20 "$LOG" >&2
  exit 1
fi
rc=0
wait "$PID" || rc=$?
echo "[live] server exited with $rc"
[[ $rc -eq 0 ]] || { tail -20 "$LOG" >&2; exit 1; }
