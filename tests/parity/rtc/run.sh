#!/usr/bin/env bash
# Regenerates fixtures/rtc/ (real-time chunking parity) with lerobot 0.6.1 on CPU in F32, on the
# tiny checkpoints and case inputs of fixtures/pi0/. Reuses the π0 fixtures' virtualenv.
#   bash tests/parity/rtc/run.sh            # writes fixtures/rtc/
#   bash tests/parity/rtc/run.sh OUT_DIR    # writes elsewhere
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
root="$(cd "$here/../../.." && pwd)"
out="${1:-$root/fixtures/rtc}"
python="${A4A_PYTHON312:-/root/.pyenv/versions/3.12.1/bin/python3.12}"
venv="${A4A_VENV_DIR:-$HOME/.cache/a4a}/pi0-lerobot"
if [ ! -x "$venv/bin/python" ]; then
  "$python" -m venv "$venv"
fi
if ! "$venv/bin/python" -c 'import lerobot, sys; sys.exit(lerobot.__version__ != "0.6.1")' 2>/dev/null; then
  "$venv/bin/pip" install --quiet -r "$root/tests/parity/pi0/requirements.txt"
fi
"$venv/bin/python" "$here/make_fixtures.py" "$out"
