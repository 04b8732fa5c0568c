#!/usr/bin/env bash
# Control-loop benchmark of the Session stream (client/examples/session_bench.rs): per mode
# (CHUNK, RTC, ENSEMBLE) at 20 and 50 Hz with 0, 100 and 300 ms of extra reply latency held on
# the client, the boundary jump, the seam disagreement and the missed ticks, as one table.
# Starts target/release/a4a-server serve on the embedded tiny π0 on a free port.
#   bash tests/bench/session/control_loop.sh [SECONDS_PER_RUN]     (default 10: ~3.5 min)
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
root="$(cd "$here/../../.." && pwd)"
secs="${1:-10}"
port="${A4A_BENCH_PORT:-50181}"
(cd "$root" && cargo build --release -p a4a-server && cargo build --release -p a4a-client --example session_bench)
bench="$root/target/release/examples/session_bench"
log="$(mktemp)"
"$root/target/release/a4a-server" serve --addr "127.0.0.1:$port" --no-metrics >"$log" 2>&1 &
server=$!
trap 'kill "$server" 2>/dev/null || true; rm -f "$log"' EXIT
for _ in $(seq 120); do
  grep -q "warm-up forward done; serving.*pi0_tiny" "$log" 2>/dev/null && break
  kill -0 "$server" || { cat "$log"; exit 1; }
  sleep 0.5
done
echo "cpu: $(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2- | sed 's/^ *//'), $(nproc) cores, $(grep -m1 -o 'gemm: [a-z0-9_-]*' "$log" || true)"
echo "load before: $(uptime)"
results="$(mktemp)"
for hz in 20 50; do
  for delay in 0 100 300; do
    for mode in chunk rtc ensemble; do
      "$bench" --endpoint "http://127.0.0.1:$port" --model pi0_tiny --mode "$mode" --hz "$hz" \
        --seconds "$secs" --simulated-delay-ms "$delay" --json >>"$results"
    done
  done
done
echo "load after: $(uptime)"
python3 - "$results" <<'PY'
import json, sys
rows = [json.loads(l) for l in open(sys.argv[1])]
print("| Hz | +ms | mode | s | boundaries | boundary max / mean | within max / mean | seam max / mean | missed (cold) | delay est. | inference p50 / max ms |")
print("|---:|---:|---|---:|---:|---|---|---|---:|---:|---|")
for r in rows:
    print(f"| {r['hz']:.0f} | {r['simulated_delay_ms']} | {r['mode']} | {r['execution_steps']} | {r['boundaries']} "
          f"| {r['boundary_jump_max']:.3f} / {r['boundary_jump_mean']:.3f} | {r['within_jump_max']:.3f} / {r['within_jump_mean']:.3f} "
          f"| {r['seam_disagreement_max']:.3f} / {r['seam_disagreement_mean']:.3f} | {r['missed_ticks']} ({r['cold_start_ticks']}) "
          f"| {r['delay_estimate_max_steps']} | {r['server_inference_ms_p50']:.0f} / {r['server_inference_ms_max']:.0f} |")
PY
rm -f "$results"
