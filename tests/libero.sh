#!/usr/bin/env bash
# The LIBERO evaluator (`a4a-eval libero`) end to end against the real simulator (tests/libero/):
# the pinned LIBERO stack (client/python/requirements-libero.txt, about 2 GB) goes into its own
# Python 3.11 virtualenv outside the tree, reused across runs; then pytest starts the debug server
# of the shared target dir on the tiny LIBERO-shaped π0 and runs one short episode, a resume and
# two simulators in parallel. Rendering is headless (EGL on Mesa's software rasteriser).
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON="${A4A_LIBERO_PYTHON:-}"
if [ -z "$PYTHON" ]; then
  for candidate in "$(pyenv root 2>/dev/null || echo /root/.pyenv)"/versions/3.11.*/bin/python3.11 "$(command -v python3.11 || true)"; do
    if [ -x "$candidate" ]; then PYTHON="$candidate"; break; fi
  done
fi
if [ -z "$PYTHON" ]; then
  echo "tests/libero.sh: needs CPython 3.11 (pyenv install 3.11, or set A4A_LIBERO_PYTHON)" >&2
  exit 1
fi
VENV="${A4A_VENV_DIR:-$HOME/.cache/a4a}/libero-py311"
TARGET_DIR="${CARGO_TARGET_DIR:-target}"

if [ ! -x "$VENV/bin/python" ]; then
  "$PYTHON" -m venv "$VENV"
fi
"$VENV/bin/pip" install --quiet -r client/python/requirements-libero.txt
# Always reinstall: the stubs must come from this checkout's proto/.
"$VENV/bin/pip" install --quiet --force-reinstall --no-deps './client/python[libero]'
rm -rf client/python/build
"$VENV/bin/pip" check

cargo build --locked -p a4a-server
export MUJOCO_GL="${MUJOCO_GL:-egl}"
export PYOPENGL_PLATFORM="${PYOPENGL_PLATFORM:-$MUJOCO_GL}"
A4A_SERVER_BIN="$(cd "$TARGET_DIR" && pwd)/debug/a4a-server" \
  "$VENV/bin/python" -m pytest -q -p no:cacheprovider tests/libero
