#!/usr/bin/env bash
# Type-checks the Grafana dashboards in deploy/grafana/ offline: each JSON file must satisfy the
# `Dashboard` type of npm @grafana/schema (dashboard schema v1), checked by TypeScript's tsc
# (shared/notes/offline-tooling.md §8; no offline dashboard linter exists). Catches unknown keys
# ("hieght"), wrong types (graphTooltip: "shared") and missing required fields; panel `options`
# and `fieldConfig` are only loosely typed there.
#
#   bash .ci/grafana-check.sh [DASHBOARD.json ...]   # default: deploy/grafana/*.json
#
# The npm packages go into $MICROSWIM_GRAFANA_CACHE (default <repo>/target/grafana-check,
# git-ignored); a second run with the same versions does no network access.
set -euo pipefail

ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
CACHE="${MICROSWIM_GRAFANA_CACHE:-$ROOT/target/grafana-check}"
# Versions verified on the project's `rust` machine (Node.js 20, npm 11).
NPM_PKGS=("@grafana/schema@13.2.3" "typescript@7.0.2")

log() { printf '[grafana-check] %s\n' "$*"; }

if (($#)); then DASHBOARDS=("$@"); else mapfile -t DASHBOARDS < <(ls "$ROOT"/deploy/grafana/*.json); fi
((${#DASHBOARDS[@]})) || { log "no dashboards found"; exit 1; }

if ! command -v npm >/dev/null; then
  log "npm missing; installing Debian's nodejs and npm"
  SUDO=""
  [[ $(id -u) -ne 0 ]] && SUDO="sudo"
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq --no-install-recommends nodejs npm >/dev/null
fi

mkdir -p "$CACHE"
stamp="$CACHE/.microswim-stamp"
want="$(printf '%s\n' "${NPM_PKGS[@]}")"
if [[ -x "$CACHE/node_modules/.bin/tsc" && -f "$stamp" && "$(cat "$stamp")" == "$want" ]]; then
  log "npm: $CACHE already has: ${NPM_PKGS[*]}"
else
  log "npm: installing ${NPM_PKGS[*]} into $CACHE"
  [[ -f "$CACHE/package.json" ]] || (cd "$CACHE" && npm init -y >/dev/null)
  (cd "$CACHE" && npm install --no-audit --no-fund --save-exact --loglevel=error "${NPM_PKGS[@]}" >/dev/null)
  printf '%s' "$want" >"$stamp"
fi

# One `<name>.check.ts` per dashboard: the JSON as a TypeScript expression that `satisfies
# Json<Dashboard>`. JSON has no enums, so Json<T> is T with each string enum replaced by its
# values (ThresholdsMode -> "absolute" | "percentage"); numeric enums (graphTooltip) and
# everything else stay as they are, unknown keys included.
rm -rf "$CACHE/check" && mkdir -p "$CACHE/check"
for f in "${DASHBOARDS[@]}"; do
  ts="$CACHE/check/$(basename "$f" .json).check.ts"
  {
    printf "import type { Dashboard } from '@grafana/schema';\nimport type { Json } from './json';\n"
    printf '// generated from %s by .ci/grafana-check.sh\nexport const dashboard = ' "$f"
    printf "%s" "$(cat "$f")"  # no newline before `satisfies` (it would end the statement)
    printf ' satisfies Json<Dashboard>;\n'
  } >"$ts"
done
cat >"$CACHE/check/json.ts" <<'TS'
export type Json<T> = T extends string ? `${T}`
  : T extends number | boolean | null | undefined ? T
  : T extends Array<infer U> ? Array<Json<U>>
  : T extends object ? { [K in keyof T]: Json<T[K]> }
  : T;
TS
cat >"$CACHE/tsconfig.json" <<'JSON'
{"compilerOptions": {"strict": true, "noEmit": true, "module": "esnext", "moduleResolution": "bundler",
                     "skipLibCheck": true, "types": []},
 "include": ["check/*.ts"]}
JSON
log "$("$CACHE/node_modules/.bin/tsc" --version): ${DASHBOARDS[*]#"$ROOT"/}"
# tsc prints errors against the generated file; line N there is line N-3 of the JSON.
"$CACHE/node_modules/.bin/tsc" -p "$CACHE"
log "ok: ${#DASHBOARDS[@]} dashboard(s) satisfy @grafana/schema's Dashboard"
