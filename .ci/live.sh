#!/usr/bin/env bash
# Live-server checks: boots the release binary on 127.0.0.1 with a throw-away store, runs
# schemathesis against its own /openapi.json, checks /metrics with promtool, then stops it
# with SIGTERM and requires a clean exit.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
BIN="$ROOT/target/release/microswim"
[[ -x "$BIN" ]] || cargo build --release --bin microswim
PORT="${MICROSWIM_LIVE_PORT:-18777}"
URL="http://127.0.0.1:$PORT"
WORK="$(mktemp -d)"
LOG="$WORK/server.log"
MICROSWIM_DB_PATH="$WORK/microswim.db" MICROSWIM_LOG_FORMAT=json "$BIN" serve --listen "127.0.0.1:$PORT" >"$LOG" 2>&1 &
PID=$!
cleanup() { kill -9 "$PID" 2>/dev/null || true; rm -rf "$WORK"; }
trap cleanup EXIT

for _ in $(seq 1 100); do
  if "$BIN" healthcheck --url "$URL/healthz" >/dev/null 2>&1; then break; fi
  sleep 0.1
done
"$BIN" healthcheck --url "$URL/healthz"
echo "[live] server up at $URL (pid $PID)"

bash "$ROOT/.ci/schemathesis.sh" "$URL"

echo "[live] promtool check metrics"
curl -fsS "$URL/metrics" > "$WORK/metrics.txt"
promtool check metrics < "$WORK/metrics.txt"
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
wait "$PID" && rc=0 || rc=$?
echo "[live] server exited with $rc"
[[ $rc -eq 0 ]] || { tail -20 "$LOG" >&2; exit 1; }
