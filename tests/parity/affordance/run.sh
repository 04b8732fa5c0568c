#!/usr/bin/env bash
# Regenerates fixtures/affordance/ (tiny stage-one checkpoints and their parity cases) with each
# family's reference stack, in the family's virtualenv outside the tree (the same environments
# as tests/parity/<family>/run.sh). `a4a-server transfer` is built first: the scripts transfer
# every stage-one checkpoint and load the result in the reference.
#   OCTO_SRC=/path/to/octo-checkout bash tests/parity/affordance/run.sh            # writes fixtures/affordance/
#   OCTO_SRC=/path/to/octo-checkout bash tests/parity/affordance/run.sh OUT_DIR    # writes elsewhere
# The Octo reference is octo's source (on no package registry, see tests/parity/octo/make_fixtures.sh);
# A4A_SKIP_OCTO=1 regenerates the other families without it.
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
root="$(cd "$here/../../.." && pwd)"
out="${1:-$root/fixtures/affordance}"
venvs="${A4A_VENV_DIR:-$HOME/.cache/a4a}"
python312=/root/.pyenv/versions/3.12.1/bin/python3.12
python311=/root/.pyenv/versions/3.11.7/bin/python3.11

(cd "$root" && cargo build --quiet -p a4a-server)
export A4A_SERVER="$root/target/debug/a4a-server"

venv() {  # venv NAME REQUIREMENTS [PYTHON]: create once, install the pins when they are missing
  local dir="$venvs/$1"
  [ -x "$dir/bin/python" ] || "${3:-$python312}" -m venv "$dir"
  "$dir/bin/pip" install --quiet -r "$2"
  echo "$dir/bin/python"
}

py="$(venv openvla-ref "$root/tests/parity/openvla/requirements.txt")"
"$py" "$here/make_openvla_fixtures.py" "$out"

py="$(venv pi0-lerobot "$root/tests/parity/pi0/requirements.txt")"
"$py" "$here/make_pi0_fixtures.py" "$out"

if [ "${A4A_SKIP_OCTO:-0}" != 1 ]; then
  if [ -z "${OCTO_SRC:-}" ] || [ ! -f "$OCTO_SRC/octo/model/octo_module.py" ]; then
    echo "run.sh: set OCTO_SRC to a checkout of the octo source (or A4A_SKIP_OCTO=1)" >&2
    exit 2
  fi
  py="$(venv octo-ref "$root/tests/parity/octo/requirements.txt" "$python311")"
  # Single-threaded XLA keeps the reference numbers independent of the machine's core count.
  XLA_FLAGS="--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1" JAX_PLATFORMS=cpu \
    "$py" "$here/make_octo_fixtures.py" --octo-src "$OCTO_SRC" --out "$out"
fi
