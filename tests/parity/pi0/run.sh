#!/usr/bin/env bash
# Regenerates fixtures/pi0/ (tiny π0 / π0.5 checkpoints, parity cases) with the real lerobot 0.6.1
# code on CPU in F32, then the same cases with lerobot in bfloat16 (cases/*.bf16.expected.*).
# The virtualenv lives outside the tree and is reused across runs.
#   bash tests/parity/pi0/run.sh            # writes fixtures/pi0/
#   bash tests/parity/pi0/run.sh OUT_DIR    # writes elsewhere (e.g. to diff against the committed set)
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
root="$(cd "$here/../../.." && pwd)"
out="${1:-$root/fixtures/pi0}"
python="${A4A_PYTHON312:-/root/.pyenv/versions/3.12.1/bin/python3.12}"
venv="${A4A_VENV_DIR:-$HOME/.cache/a4a}/pi0-lerobot"
if [ ! -x "$venv/bin/python" ]; then
  "$python" -m venv "$venv"
fi
if ! "$venv/bin/python" -c 'import lerobot, sys; sys.exit(lerobot.__version__ != "0.6.1")' 2>/dev/null; then
  "$venv/bin/pip" install --quiet -r "$here/requirements.txt"
fi
"$venv/bin/python" "$here/make_fixtures.py" "$out"
"$venv/bin/python" "$here/make_bf16_cases.py" "$out"
