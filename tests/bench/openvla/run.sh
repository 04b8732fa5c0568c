#!/usr/bin/env bash
# OpenVLA / OFT benchmark: candle (release build) against the PyTorch reference, in one run, on
# tiny and ~50M-parameter checkpoints generated into bench-data/ (never committed).
# Usage: tests/bench/openvla/run.sh [ITERS]
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
root="$(cd "$here/../../.." && pwd)"
venv="${A4A_VENV_DIR:-$HOME/.cache/a4a}/openvla-ref"
python=/root/.pyenv/versions/3.12.1/bin/python3.12
[ -x "$python" ] || python=/root/.pyenv/versions/3.11.7/bin/python3.11
[ -x "$venv/bin/python" ] || "$python" -m venv "$venv"
"$venv/bin/pip" install --quiet -r "$root/tests/parity/openvla/requirements.txt"
(cd "$root" && cargo build --release --quiet -p a4a-models --example openvla_bench)
echo "uptime before: $(uptime)"
"$venv/bin/python" "$here/bench.py" --out "$root/bench-data/openvla" \
  --rust "$root/target/release/examples/openvla_bench" --iters "${1:-5}"
echo "uptime after: $(uptime)"
