#!/usr/bin/env bash
# Octo at real size (octo-small-1.5, random weights in the real parameter tree): a4a (release)
# and the JAX reference (after compilation), measured in one run on this machine.
#
#   bash tests/bench/octo_bench.sh OCTO_CHECKOUT [ITERS]
#
# The checkpoint (0.5 GB) is generated on demand into bench-data/ (git-ignored), never committed.
set -euo pipefail
root="$(cd "$(dirname "$0")/../.." && pwd)"
octo_src="${1:-${OCTO_SRC:-}}"
iters="${2:-10}"
[ -n "$octo_src" ] || { echo "usage: $0 OCTO_CHECKOUT [ITERS]" >&2; exit 2; }
model="$root/bench-data/octo-small-random"
if [ ! -f "$model/config.json" ]; then
  bash "$root/tests/parity/octo/make_fixtures.sh" "$octo_src" bench --dir "$model"
fi
venv="${A4A_VENV_DIR:-$HOME/.cache/a4a}/octo-ref"
cd "$root"
cargo build --release -q -p a4a-models --example octo_bench
# Interleaved per batch size, so both sides see the same machine load.
for batch in 1 8; do
  echo "# uptime: $(uptime)"
  JAX_PLATFORMS=cpu "$venv/bin/python" tests/bench/octo_bench_jax.py --octo-src "$octo_src" --model "$model" \
    --iters "$iters" --batches "$batch" 2> >(grep -v -i warn >&2)
  ./target/release/examples/octo_bench "$model" "$iters" "$batch"
done
echo "# uptime: $(uptime)"
