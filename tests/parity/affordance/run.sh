#!/usr/bin/env bash
# Regenerates fixtures/affordance/ (tiny stage-one checkpoints and their parity cases) with each
# family's reference stack, in the family's virtualenv outside the tree (the same environments
# as tests/parity/<family>/run.sh). `a4a-server transfer` is built first: the scripts transfer
# every stage-one checkpoint and load the result in the reference.
#   bash tests/parity/affordance/run.sh            # writes fixtures/affordance/
#   bash tests/parity/affordance/run.sh OUT_DIR    # writes elsewhere (e.g. to diff against the committed set)
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
root="$(cd "$here/../../.." && pwd)"
out="${1:-$root/fixtures/affordance}"
venvs="${A4A_VENV_DIR:-$HOME/.cache/a4a}"
python312=/root/.pyenv/versions/3.12.1/bin/python3.12

(cd "$root" && cargo build --quiet -p a4a-server)
export A4A_SERVER="$root/target/debug/a4a-server"

venv() {  # venv NAME REQUIREMENTS: create once, install the pins when they are missing
  local dir="$venvs/$1"
  [ -x "$dir/bin/python" ] || "$python312" -m venv "$dir"
  "$dir/bin/pip" install --quiet -r "$2"
  echo "$dir/bin/python"
}

py="$(venv openvla-ref "$root/tests/parity/openvla/requirements.txt")"
"$py" "$here/make_openvla_fixtures.py" "$out"

py="$(venv pi0-lerobot "$root/tests/parity/pi0/requirements.txt")"
"$py" "$here/make_pi0_fixtures.py" "$out"
