#!/usr/bin/env bash
# The openpi endpoint against the real `openpi-client` from PyPI (tests/openpi/): pinned into its
# own virtualenv outside the tree (openpi-client needs numpy < 2), then pytest starts the debug
# server of the shared target dir with `--openpi-addr`.
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON="${A4A_PYTHON:-/root/.pyenv/versions/3.12.1/bin/python3.12}"
[ -x "$PYTHON" ] || PYTHON=python3
VENV="${A4A_VENV_DIR:-$HOME/.cache/a4a}/openpi-client"
TARGET_DIR="${CARGO_TARGET_DIR:-target}"

if [ ! -x "$VENV/bin/python" ]; then
  "$PYTHON" -m venv "$VENV"
fi
"$VENV/bin/pip" install --quiet -r tests/openpi/requirements.txt

cargo build --locked -p a4a-server
# websockets >= 14 warns that openpi-client uses its legacy connect(); behaviour is unchanged.
A4A_SERVER_BIN="$(cd "$TARGET_DIR" && pwd)/debug/a4a-server" \
  "$VENV/bin/python" -m pytest -q -p no:cacheprovider -W ignore::DeprecationWarning tests/openpi
