#!/usr/bin/env bash
# The manual real-browser check of `comic view` (not run by CI). Its tools, once:
#   bash docs/viewer/install_check_tools.sh   # Debian's chromium; node, playwright-core from npm
# Headless Chromium loads the viewer of a clip (CLIP of DATA; a looped walk travels 10 m), of a
# run's policy on that clip (RUN: a tracking run directory, or pretrained) and the page `--save`
# writes; it fails if any request leaves 127.0.0.1 (the saved page: if it makes any). Screenshots,
# for a person to look at, go to OUT (default: a new temporary directory; never docs/viewer/,
# whose committed ones a person replaces by hand): clip.png and policy.png at the track's last
# frame (the camera following the body), policy_offline.png the saved page paused at time 0 (its
# first frame). The servers, browser profiles, logs and the saved page are removed at the end.
#   bash docs/viewer/browser_check.sh [--out OUT] RUN [CLIP [DATA]]
#   e.g. bash docs/viewer/browser_check.sh pretrained deepmimic_walk_loop deepmimic_loops
set -euo pipefail
cd "$(dirname "$0")/../.."
out=""
if [ "${1:-}" = "--out" ]; then out=$2; shift 2; fi
if [ $# -lt 1 ]; then sed -n 's/^#   //p' "$0"; exit 2; fi
run=$1 clip=${2:-deepmimic_walk_loop} data=${3:-deepmimic_loops}
here=$(pwd -P)/docs/viewer
out=${out:-$(mktemp -d -t comic-viewer-check.XXXXXX)}
mkdir -p "$out"
if [ "$(cd "$out" && pwd -P)" = "$here" ]; then
  echo "--out $out: not over the committed screenshots (copy the ones to keep there by hand)"
  exit 2
fi
command -v node > /dev/null && [ -d "$here/node_modules/playwright-core" ] && [ -x "${CHROMIUM:-/usr/bin/chromium}" ] \
  || { echo "missing node, playwright-core or chromium: bash docs/viewer/install_check_tools.sh"; exit 2; }
tmp=$(mktemp -d -t comic-viewer-work.XXXXXX)
pids=()
cleanup() {
  for p in "${pids[@]}"; do kill -TERM "$p" 2> /dev/null || true; done
  for p in "${pids[@]}"; do wait "$p" 2> /dev/null || true; done
  rm -rf "$tmp"
}
trap cleanup EXIT
check() { TMPDIR=$tmp node "$here/browser_check.mjs" "$@"; }
url=""
serve() {  # serve "comic view ARGS" on a free port; sets $url once the page answers
  local log=$tmp/view_${#pids[@]}.log
  uv run --frozen comic view "$@" --port 0 > "$log" 2>&1 &
  pids+=($!)
  for _ in $(seq 600); do
    url=$(grep -o 'http://127\.0\.0\.1:[0-9]*' "$log" | head -n 1 || true)
    [ -n "$url" ] && curl -sf "$url/" > /dev/null && return
    sleep 1
  done
  echo "comic view $* did not start:"; cat "$log"; exit 1
}
serve "$clip" --data "$data"
check "$url/" "$out/clip.png" 5 --last-frame
serve "$run" --show "$clip"
check "$url/" "$out/policy.png" 5 --last-frame
uv run --frozen comic view "$run" --show "$clip" --save "$tmp/policy.html"
check "file://$tmp/policy.html" "$out/policy_offline.png" 3 --first-frame
echo "screenshots in $out"
