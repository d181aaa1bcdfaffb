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
# Checks (the server must pass all of them):
#   not_a_server_error           no 5xx for any generated request (valid or invalid)
#   status_code_conformance      every status code returned is declared for the operation
#   content_type_conformance     Content-Type matches the declared media types
#   response_schema_conformance  bodies match the declared response schemas
#   unsupported_method           undeclared methods (TRACE, PUT, ...) get 405 with an Allow header;
#                                kept on purpose: axum's method router does exactly that, so a
#                                failure means a custom fallback broke it.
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
CHECKS=not_a_server_error,status_code_conformance,content_type_conformance,response_schema_conformance,unsupported_method

AUTH=()
if [[ -n "${MICROSWIM_API_KEY:-}" ]]; then
  AUTH=(--header "Authorization: Bearer $MICROSWIM_API_KEY")
fi

[[ -x "$VENV/bin/schemathesis" ]] || bash "$ROOT/.ci/tools.sh"
mkdir -p "$REPORT_DIR"
cd "$REPORT_DIR"

echo "[schemathesis] target $URL/openapi.json, max $MAX_EXAMPLES examples/operation, seed $SEED, limit ${TIMEOUT}s"
echo "[schemathesis] checks: $CHECKS"
echo "[schemathesis] authentication: ${MICROSWIM_API_KEY:+API key (header)}${MICROSWIM_API_KEY:-none}" | sed 's/msk_[0-9a-f_]*/…/' 
echo "[schemathesis] reports: $REPORT_DIR"
t0=$SECONDS
rc=0
timeout --kill-after=10 "$TIMEOUT" "$VENV/bin/schemathesis" run "$URL/openapi.json" \
  --url "$URL" \
  "${AUTH[@]}" \
  --checks "$CHECKS" \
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
