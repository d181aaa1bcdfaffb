#!/usr/bin/env bash
# The dashboard in a real browser: Debian's Chromium driven by playwright-core (both installed
# here when missing; playwright-core into target/browser-tools, git-ignored), against a
# running server. Screenshots: target/browser/*.png.
#
#   bash .ci/browser.sh http://127.0.0.1:8080 tests/data/circle_default.ultrasound.csv
# Env: MICROSWIM_API_KEY (sent by the page and by the test when set).
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
URL="${1:?usage: browser.sh URL RUN_CSV}"
RUN="${2:?usage: browser.sh URL RUN_CSV}"
PLAYWRIGHT_VERSION=1.64.1
if [[ ! -x /usr/bin/chromium ]]; then
  echo "[browser] installing Debian's chromium"
  DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends chromium >/dev/null \
    || { apt-get update >/dev/null && DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends chromium >/dev/null; }
fi
TOOLS="$ROOT/target/browser-tools"
if [[ ! -d "$TOOLS/node_modules/playwright-core" ]]; then
  echo "[browser] installing playwright-core@$PLAYWRIGHT_VERSION"
  mkdir -p "$TOOLS"
  (cd "$TOOLS" && npm install --silent --no-audit --no-fund "playwright-core@$PLAYWRIGHT_VERSION" >/dev/null)
fi
# ESM resolves packages from the script's directory upwards: run a copy inside the tools dir.
cp "$ROOT/tests/browser/dashboard.mjs" "$TOOLS/dashboard.mjs"
SCREENSHOT_DIR="$ROOT/target/browser" node "$TOOLS/dashboard.mjs" "$URL" "$RUN"
