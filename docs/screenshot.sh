#!/usr/bin/env bash
# Render a recording in the rerun web viewer with headless Chromium and save a PNG of the default
# blueprint (how README's screenshot was made). The native viewer needs a GPU surface that Xvfb +
# llvmpipe could not give here (black window with Vulkan, missing R32Float with GL); the web viewer on
# Chromium's SwiftShader WebGL renders.
#   needs: apt-get install chromium
#   usage: docs/screenshot.sh run/run.rrd docs/rerun_screenshot.png
set -euo pipefail
RRD=${1:-run/run.rrd}
PNG=${2:-docs/rerun_screenshot.png}
RERUN=${RERUN:-.venv/bin/rerun}
PORT=${PORT:-9191}
"$RERUN" "$RRD" --web-viewer --web-viewer-port "$PORT" --renderer webgl >/tmp/tsm_rerun_web.log 2>&1 &
VIEWER=$!
trap 'kill $VIEWER 2>/dev/null || true' EXIT
for _ in $(seq 1 30); do curl -sf -o /dev/null "http://127.0.0.1:$PORT/" && break; sleep 1; done
URL="http://127.0.0.1:$PORT?url=rerun%2Bhttp%3A%2F%2Flocalhost%3A9876%2Fproxy&renderer=webgl"
timeout 400 chromium --headless=new --no-sandbox --use-angle=swiftshader --enable-unsafe-swiftshader \
  --ignore-gpu-blocklist --window-size=1600,900 --virtual-time-budget=${BUDGET_MS:-120000} --screenshot="$PNG" "$URL" \
  >/tmp/tsm_chromium.log 2>&1
echo "wrote $PNG"
