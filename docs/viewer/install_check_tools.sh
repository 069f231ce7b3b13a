#!/usr/bin/env bash
# Installs what docs/viewer/browser_check.sh needs (once): Debian's Chromium (`apt-get install
# chromium`, as root or through sudo), node and npm (Debian's `nodejs` and `npm`, where node is
# missing), and playwright-core from npm into docs/viewer/node_modules (gitignored; no browser is
# downloaded, the check drives the system's Chromium).
#   bash docs/viewer/install_check_tools.sh
set -euo pipefail
cd "$(dirname "$0")"
sudo=""
[ "$(id -u)" -eq 0 ] || sudo=sudo
need=()
command -v chromium > /dev/null || need+=(chromium)
command -v node > /dev/null || need+=(nodejs)
command -v npm > /dev/null || need+=(npm)
if [ ${#need[@]} -gt 0 ]; then
  $sudo apt-get update
  $sudo apt-get install -y --no-install-recommends "${need[@]}"
fi
# a local folder beside the check (docs/viewer/node_modules), not the repository's package.json
PLAYWRIGHT_SKIP_BROWSER_DOWNLOAD=1 npm install --no-save --no-package-lock --prefix . playwright-core
echo "chromium: $(command -v chromium) ($(chromium --version 2> /dev/null || echo '?'))"
echo "node: $(node --version); playwright-core: $(node -p 'require("playwright-core/package.json").version')"
