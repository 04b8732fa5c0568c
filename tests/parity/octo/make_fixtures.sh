#!/usr/bin/env bash
# Regenerates fixtures/octo/ from the Octo reference implementation (JAX/Flax, CPU).
#
#   bash tests/parity/octo/make_fixtures.sh /path/to/octo-checkout
#
# The octo source is not on any package registry: pass a checkout of the octo repository
# (or set OCTO_SRC). The committed fixtures were made from commit
# 241fb3514b7c40957a86d869fecb7c7fc353f540 (the 1.5 release plus a setup.py fix).
# The virtualenv (pinned in requirements.txt) lives outside the tree.
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
root="$(cd "$here/../../.." && pwd)"
octo_src="${1:-${OCTO_SRC:-}}"
if [ -z "$octo_src" ] || [ ! -f "$octo_src/octo/model/octo_module.py" ]; then
  echo "usage: $0 OCTO_CHECKOUT (or OCTO_SRC=...): a checkout of the octo source repository" >&2
  exit 2
fi
venv="${A4A_VENV_DIR:-$HOME/.cache/a4a}/octo-ref"
python="${PYTHON311:-/root/.pyenv/versions/3.11.7/bin/python3.11}"
if [ ! -x "$venv/bin/python" ]; then
  "$python" -m venv "$venv"
  "$venv/bin/pip" install -q -r "$here/requirements.txt"
fi
# Single-threaded XLA keeps the reference numbers independent of the machine's core count.
export XLA_FLAGS="--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"
export JAX_PLATFORMS=cpu
exec "$venv/bin/python" "$here/make_fixtures.py" --octo-src "$octo_src" --out "$root/fixtures/octo" "${@:2}"
