#!/usr/bin/env bash
# π0 / π0.5 CPU benchmark, a4a against lerobot 0.6.1 in one run (see bench.py and
# docs/benchmarks.md). Builds the release binary, generates the ~50M-parameter checkpoints into
# bench-data/pi0 (git-ignored) and reuses the parity virtualenv.
#   bash tests/bench/pi0/run.sh [--threads N] [--iters N] [--batches 1,8] [--kinds pi0,pi05]
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
root="$(cd "$here/../../.." && pwd)"
python="${A4A_PYTHON312:-/root/.pyenv/versions/3.12.1/bin/python3.12}"
venv="${A4A_VENV_DIR:-$HOME/.cache/a4a}/pi0-lerobot"
if ! "$venv/bin/python" -c 'import lerobot, sys; sys.exit(lerobot.__version__ != "0.6.1")' 2>/dev/null; then
  [ -x "$venv/bin/python" ] || "$python" -m venv "$venv"
  "$venv/bin/pip" install --quiet -r "$root/tests/parity/pi0/requirements.txt"
fi
(cd "$root" && cargo build --release -p a4a-server)
uptime
"$venv/bin/python" "$here/bench.py" --a4a "$root/target/release/a4a-server" --out "$root/bench-data/pi0" "$@"
uptime
