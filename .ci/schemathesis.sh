#!/usr/bin/env bash
# Property-based API test of a running microswim server against its own /openapi.json.
#
#   bash .ci/schemathesis.sh http://127.0.0.1:8080
#
# Env knobs: SCHEMATHESIS_MAX_EXAMPLES (default 30 per operation), SCHEMATHESIS_SEED (default 1,
# reproducible), SCHEMATHESIS_TIMEOUT (whole-run wall clock limit, default 300 s),
# SCHEMATHESIS_REPORT_DIR (default /tmp/microswim-schemathesis), MICROSWIM_VENV,
# MICROSWIM_API_KEY (sent as `Authorization: Bearer …` with every request when set).
# Reports: junit.xml and events.ndjson in the report dir (overwritten each run); schemathesis' own state
# (.hypothesis/, .schemathesis/) is kept there too, not in the repository.
#
# Checks: all of them (each is on by default, max_response_time at 10 s in the .toml; no --checks
# is passed, which would override the .toml's per-operation entries): no 5xx, declared status
# codes, content types, headers
# and response schemas; schema-valid requests accepted (positive_data_acceptance) and
# schema-violating ones refused (negative_data_rejection); missing required headers and bad
# credentials refused; undeclared methods 405 with `Allow`; deleted resources gone and
# created ones available; one tenant's objects not another's. One check is off for one
# sub-resource (the simulation, which a new session does not have; see the .toml).
# `.ci/schemathesis.toml` (read with --config-file) widens, per operation and with its
# reason, the statuses two checks accept: 101 for the WebSocket upgrades, and 422 for
# schema-valid data where a rule spans several values or the session's state.
# `.ci/schemathesis_hooks.py` closes a connection after a 101: schemathesis' HTTP client is not
# a WebSocket client and would otherwise read the stream's frames as its next HTTP response.
# Phases: examples, coverage, fuzzing and the stateful phase, which follows the document's
# links (create a session → frames → ρ → replay and ρ jobs; see src/api/doc.rs).
# The server must run with a high `auth_failures_per_min` (as .ci/live.sh starts it): the
# ignored_auth and missing-header checks send bad credentials on purpose, and the default
# (30 per minute and address) would answer the rest of the run 429.
# Only loopback targets are accepted: the server under test must run on this machine.
set -euo pipefail

ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
VENV="${MICROSWIM_VENV:-$ROOT/.venv}"
URL="${1:-}"
if [[ -z "$URL" ]]; then
  echo "usage: $0 SERVER_URL   (e.g. http://127.0.0.1:8080)" >&2
  exit 2
fi
URL="${URL%/}"
case "$URL" in
  http://127.*|http://localhost*|http://\[::1\]*) ;;
  *) echo "schemathesis.sh: refusing non-loopback target $URL" >&2; exit 2 ;;
esac

MAX_EXAMPLES="${SCHEMATHESIS_MAX_EXAMPLES:-30}"
SEED="${SCHEMATHESIS_SEED:-1}"
TIMEOUT="${SCHEMATHESIS_TIMEOUT:-300}"
REPORT_DIR="${SCHEMATHESIS_REPORT_DIR:-/tmp/microswim-schemathesis}"

AUTH=()
if [[ -n "${MICROSWIM_API_KEY:-}" ]]; then
  AUTH=(--header "Authorization: Bearer $MICROSWIM_API_KEY")
fi

[[ -x "$VENV/bin/schemathesis" ]] || bash "$ROOT/.ci/tools.sh"
mkdir -p "$REPORT_DIR"
cd "$REPORT_DIR"

echo "[schemathesis] target $URL/openapi.json, max $MAX_EXAMPLES examples/operation, seed $SEED, limit ${TIMEOUT}s"
echo "[schemathesis] checks: all (set and widened per operation in .ci/schemathesis.toml)"
echo "[schemathesis] authentication: ${MICROSWIM_API_KEY:+API key (header)}${MICROSWIM_API_KEY:-none}" | sed 's/msk_[0-9a-f_]*/…/' 
echo "[schemathesis] reports: $REPORT_DIR"
t0=$SECONDS
rc=0
SCHEMATHESIS_HOOKS="$ROOT/.ci/schemathesis_hooks.py" \
  timeout --kill-after=10 "$TIMEOUT" "$VENV/bin/schemathesis" \
  --config-file "$ROOT/.ci/schemathesis.toml" run "$URL/openapi.json" \
  --url "$URL" \
  "${AUTH[@]}" \
  --max-examples "$MAX_EXAMPLES" \
  --seed "$SEED" \
  --workers 1 \
  --wait-for-schema 30 \
  --request-timeout 10 \
  --no-color \
  --report junit,ndjson \
  --report-junit-path "$REPORT_DIR/junit.xml" \
  --report-ndjson-path "$REPORT_DIR/events.ndjson" || rc=$?
if [[ $rc == 124 || $rc == 137 ]]; then
  echo "[schemathesis] FAIL: run exceeded ${TIMEOUT}s" >&2
fi
echo "[schemathesis] exit code $rc after $((SECONDS - t0)) s; JUnit: $REPORT_DIR/junit.xml"
exit "$rc"
