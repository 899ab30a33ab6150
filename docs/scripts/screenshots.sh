#!/usr/bin/env bash
# Screenshots of the built site in headless Chromium (Debian: apt-get install chromium), for a
# look at it as a reader sees it: the home page, the API reference and a notebook page.
#   mkdocs build --strict && bash docs/scripts/screenshots.sh [OUT_DIR]   (default /tmp/site-shots)
set -euo pipefail
cd "$(dirname "$0")/../.."
out="${1:-/tmp/site-shots}"
mkdir -p "$out"
port=8765
python -m http.server "$port" --bind 127.0.0.1 --directory site >/dev/null 2>&1 &
server=$!
trap 'kill "$server"' EXIT
sleep 1
shoot() {  # NAME PATH [HEIGHT]
  chromium --headless --no-sandbox --disable-gpu --hide-scrollbars --window-size="1280,${3:-1600}" \
    --virtual-time-budget=5000 --screenshot="$out/$1.png" "http://127.0.0.1:$port/$2" 2>/dev/null
  echo "$out/$1.png"
}
shoot home ""
shoot api "api/refinement/" 2400
shoot notebook "notebooks/03_corner_refinement/" 2400
shoot paper "paper/"
