#!/usr/bin/env bash
# The manual real-browser check of `comic view` (not run by CI; needs node, playwright-core and a
# Chromium, e.g. Debian's `apt-get install chromium`; once: `(cd docs/viewer && npm install --no-save
# playwright-core)`): headless Chromium loads the viewer of a clip,
# of a run's policy (RUN, a tracking run directory) and the page `--save` writes, fails if any
# request leaves 127.0.0.1, and writes the screenshots to docs/viewer/ for a person to look at.
#   bash docs/viewer/browser_check.sh RUN [CLIP]
set -euo pipefail
cd "$(dirname "$0")/../.."
run=$1 clip=${2:-deepmimic_walk} out=docs/viewer tmp=$(mktemp -d)
check() { node "$out/browser_check.mjs" "$@"; }
serve() {  # serve "comic view" ARGS on port $1 until the page answers
  local port=$1; shift
  uv run --frozen comic view "$@" --port "$port" > "$tmp/view_$port.log" 2>&1 &
  pids+=($!)
  for _ in $(seq 300); do curl -sf "http://127.0.0.1:$port/" > /dev/null && return; sleep 1; done
  echo "comic view on port $port did not start"; cat "$tmp/view_$port.log"; exit 1
}
pids=()
trap 'for p in "${pids[@]}"; do kill "$p" 2> /dev/null || true; done' EXIT
serve 8091 "$clip"
check http://127.0.0.1:8091/ "$out/clip.png" 5
serve 8092 "$run" --show "$clip"
check http://127.0.0.1:8092/ "$out/policy.png" 5
uv run --frozen comic view "$run" --show "$clip" --save "$tmp/policy.html"
check "file://$tmp/policy.html" "$out/policy_offline.png" 3
