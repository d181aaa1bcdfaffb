#!/usr/bin/env bash
# Live checks of a real `microswim serve` on loopback (called by .ci/run when present):
#   1. start the release binary on a free port, wait for /healthz via `microswim healthcheck`;
#   2. stream a shared/data run through the WebSocket with examples/stream_frames.py;
#   3. schemathesis against /openapi.json (.ci/schemathesis.sh);
#   4. `promtool check metrics` on /metrics after that traffic: must print nothing;
#   5. SIGTERM: the process must exit 0 within shutdown_grace_secs.
# Env: MICROSWIM_BIN (default target/release/microswim, built if missing), MICROSWIM_VENV,
# MICROSWIM_SHARED (default ../shared).
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
BIN="${MICROSWIM_BIN:-$ROOT/target/release/microswim}"
VENV="${MICROSWIM_VENV:-$ROOT/.venv}"
SHARED="${MICROSWIM_SHARED:-$(cd .. && pwd)/shared}"
[[ -x "$BIN" ]] || cargo build --release --bin microswim
[[ -x "$VENV/bin/python" ]] || bash "$ROOT/.ci/tools.sh"

LOG="$(mktemp /tmp/microswim-live.XXXXXX.log)"
"$BIN" serve --listen 127.0.0.1:0 --log-format json --shutdown-grace-secs 5 2>"$LOG" &
PID=$!
cleanup() { kill "$PID" 2>/dev/null || true; }
trap cleanup EXIT

ADDR=""
for _ in $(seq 1 100); do
  ADDR="$(grep -o '"addr":"127\.0\.0\.1:[0-9]*"' "$LOG" | head -1 | cut -d'"' -f4 || true)"
  [[ -n "$ADDR" ]] && break
  sleep 0.1
done
[[ -n "$ADDR" ]] || { echo "[live] server did not start:"; cat "$LOG"; exit 1; }
URL="http://$ADDR"
"$BIN" healthcheck --url "$URL/healthz"
echo "[live] serving at $URL (pid $PID)"

RUN="$SHARED/data/circle_default.ultrasound.csv"
if [[ -f "$RUN" ]]; then
  echo "[live] streaming $RUN over the WebSocket"
  "$VENV/bin/python" examples/stream_frames.py "$RUN" --url "$URL" --estimator sdc | tail -3
else
  echo "[live] note: $RUN not found; skipping the stream smoke test"
fi

bash "$ROOT/.ci/schemathesis.sh" "$URL"

echo "[live] promtool check metrics"
curl -fsS "$URL/metrics" >"$LOG.metrics"
out="$(promtool check metrics <"$LOG.metrics" 2>&1 || true)"
if [[ -n "$out" ]]; then
  echo "[live] promtool: $out"
  exit 1
fi

echo "[live] SIGTERM"
kill -TERM "$PID"
for _ in $(seq 1 100); do
  kill -0 "$PID" 2>/dev/null || break
  sleep 0.1
done
if kill -0 "$PID" 2>/dev/null; then
  echo "[live] server still running 10 s after SIGTERM"
  exit 1
fi
rc=0
wait "$PID" || rc=$?
if [[ $rc != 0 ]]; then
  echo "[live] server exited $rc"
  exit 1
fi
echo "[live] server exited 0"
trap - EXIT
rm -f "$LOG" "$LOG.metrics"
