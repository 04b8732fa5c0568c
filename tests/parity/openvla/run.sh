#!/usr/bin/env bash
# Regenerates fixtures/openvla/ (tiny OpenVLA and OFT checkpoints, parity cases) with the reference
# stack pinned in requirements.txt, in a virtualenv outside the tree.
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
root="$(cd "$here/../../.." && pwd)"
venv="${A4A_VENV_DIR:-$HOME/.cache/a4a}/openvla-ref"
python=/root/.pyenv/versions/3.12.1/bin/python3.12
[ -x "$python" ] || python=/root/.pyenv/versions/3.11.7/bin/python3.11
if [ ! -x "$venv/bin/python" ]; then
  "$python" -m venv "$venv"
fi
"$venv/bin/pip" install --quiet -r "$here/requirements.txt"
"$venv/bin/python" "$here/make_fixtures.py" "$root/fixtures/openvla"
