#!/usr/bin/env bash
# What real-time chunking adds to a π0 forward and to one denoising step, at batch 1 and 8, on
# the ~50M "small" π0 of tests/bench/pi0 (built into bench-data/pi0 if missing, never
# committed), plain and guided interleaved in one run (models/examples/rtc_bench.rs).
#   bash tests/bench/session/rtc_overhead.sh [REPS]        (default 7 A/B pairs per batch size)
# A4A_RTC_DELAY / A4A_RTC_EXECUTE change the prefix (default delay 4, 25 of 50 steps executed).
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
root="$(cd "$here/../../.." && pwd)"
reps="${1:-7}"
out="$root/bench-data/pi0"
venv="${A4A_VENV_DIR:-$HOME/.cache/a4a}/pi0-lerobot"
if [ ! -f "$out/pi0_small/model.safetensors" ] || [ ! -f "$out/in_b1.safetensors" ] || [ ! -f "$out/in_b8.safetensors" ]; then
  [ -x "$venv/bin/python" ] || { echo "needs the lerobot virtualenv of tests/bench/pi0/run.sh ($venv)" >&2; exit 1; }
  (cd "$root/tests/bench/pi0" && "$venv/bin/python" -c '
import sys, bench
out = sys.argv[1]
print("built", bench.build("pi0", out))
for b in (1, 8):
    print("wrote", bench.inputs(out, b)[0])
' "$out")
fi
(cd "$root" && cargo build --release -p a4a-models --example rtc_bench)
echo "cpu: $(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2- | sed 's/^ *//'), $(nproc) cores"
echo "load before: $(uptime)"
"$root/target/release/examples/rtc_bench" "$out/pi0_small" "$reps" "$out/in_b1.safetensors" "$out/in_b8.safetensors"
echo "load after: $(uptime)"
