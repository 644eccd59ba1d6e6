#!/usr/bin/env bash
# Render a report.html in headless Chromium (Debian's `chromium` package) and save a screenshot.
# usage: scripts/screenshot_report.sh REPORT_DIR/report.html OUT.png [HEIGHT]
set -euo pipefail
html=$(realpath "$1"); out=$2; height=${3:-6000}
profile=$(mktemp -d)
trap 'rm -rf "$profile"' EXIT
chromium --headless --no-sandbox --disable-gpu --disable-quic --no-first-run --disable-background-networking \
  --disable-component-update --disable-sync --user-data-dir="$profile" --hide-scrollbars \
  --window-size=1200,"$height" --screenshot="$out" "file://$html" 2>/dev/null
echo "screenshot: $out"
