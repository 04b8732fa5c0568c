#!/usr/bin/env bash
# The Python client's pytest suite against a server it starts (client/python/tests/conftest.py):
# installs the pinned test environment and the package (`pip install ./client/python`, which
# generates the stubs from proto/) into a virtualenv outside the tree, then runs pytest against
# the debug build of the shared target dir.
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON="${A4A_PYTHON:-/root/.pyenv/versions/3.12.1/bin/python3.12}"
[ -x "$PYTHON" ] || PYTHON=python3
VENV="${A4A_VENV_DIR:-$HOME/.cache/a4a}/pyclient"
TARGET_DIR="${CARGO_TARGET_DIR:-target}"

if [ ! -x "$VENV/bin/python" ]; then
  "$PYTHON" -m venv "$VENV"
fi
"$VENV/bin/pip" install --quiet -r client/python/requirements-test.txt
# Always reinstall: the stubs must come from this checkout's proto/.
"$VENV/bin/pip" install --quiet --force-reinstall --no-deps ./client/python
rm -rf client/python/build

cargo build --locked -p a4a-server
A4A_SERVER_BIN="$(cd "$TARGET_DIR" && pwd)/debug/a4a-server" \
  "$VENV/bin/python" -m pytest -q -p no:cacheprovider client/python/tests
