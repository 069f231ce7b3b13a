#!/usr/bin/env bash
# Make the peer's virtual environment (default .peer-venv in the current directory) with pip: PyTorch 2.13.0 CPU
# and Stable-Baselines3, pinned in requirements.txt beside this script.
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
venv="${1:-$PWD/.peer-venv}"
[ -x "$venv/bin/python" ] || python3 -m venv "$venv"
"$venv/bin/pip" install --quiet -r "$here/requirements.txt"
echo "$venv"
