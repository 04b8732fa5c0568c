#!/usr/bin/env bash
# Affordance benchmark (docs/benchmarks.md, "Affordances"): PredictAffordance next to Predict on
# one ~50M-parameter π0 backbone, and the robust rigid fit of 256 points x 16 steps, release
# build, in one run. Checkpoints are generated into bench-data/affordance/ (never committed).
# Usage: tests/bench/affordance/run.sh [ITERS]
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
root="$(cd "$here/../../.." && pwd)"
venv="${A4A_VENV_DIR:-$HOME/.cache/a4a}/pi0-lerobot"
[ -x "$venv/bin/python" ] || /root/.pyenv/versions/3.12.1/bin/python3.12 -m venv "$venv"
"$venv/bin/pip" install --quiet -r "$root/tests/parity/pi0/requirements.txt"
data="$root/bench-data/affordance"
[ -f "$data/pi0_medium_stage1_h50/config.json" ] || "$venv/bin/python" "$here/make_pi0_bench.py" "$data"
(cd "$root" && cargo build --release --quiet -p a4a-models --example affordance_bench --example bench_rigid_fit)
echo "uptime before: $(uptime)"
"$root/target/release/examples/affordance_bench" "${1:-10}" \
  "$data/pi0_medium" "$data/pi0_medium_stage1_h50" "$data/pi0_medium_stage1_h16"
"$root/target/release/examples/bench_rigid_fit" 500
echo "uptime after: $(uptime)"
