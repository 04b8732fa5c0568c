#!/usr/bin/env bash
# Serving benchmark (docs/benchmarks.md, "Serving"): a4a-loadtest against the embedded tiny pi0
# (release build) at 1, 4 and 16 closed-loop clients, with batching off (max_batch 1) and on
# (max_batch 16, natural batching), one 224x224 raw RGB8 image per request, then open-loop rates.
# The server is pinned to CPU 0 with RAYON_NUM_THREADS=1, the load generator to CPU 1 (when the
# machine has two CPUs or more). JSON reports go to bench-data/serving/ (git-ignored); a markdown
# table goes to stdout. Loopback only; every run is bounded in requests and time.
# Usage: tests/bench/serving/run.sh [REQUESTS_PER_POINT]
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
root="$(cd "$here/../../.." && pwd)"
cd "$root"
requests="${1:-300}"
out="$root/bench-data/serving"
mkdir -p "$out"
rm -f "$out"/*.json
python=/root/.pyenv/versions/3.12.1/bin/python3.12
[ -x "$python" ] || python=python3

cargo build --release --locked --quiet -p a4a-server -p a4a-loadtest
server_bin="${CARGO_TARGET_DIR:-target}/release/a4a-server"
loadtest_bin="${CARGO_TARGET_DIR:-target}/release/a4a-loadtest"
if [ "$(nproc)" -ge 2 ]; then pin_server=(taskset -c 0); pin_load=(taskset -c 1); else pin_server=(); pin_load=(); fi

port="$("$python" -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')"
addr="127.0.0.1:$port"
server_pid=""
trap '[ -n "$server_pid" ] && kill "$server_pid" 2>/dev/null || true' EXIT

start_server() { # max_batch
  RAYON_NUM_THREADS=1 RUST_LOG=warn "${pin_server[@]}" "$server_bin" serve --addr "$addr" --no-metrics \
    --max-batch "$1" --max-delay-ms 0 --queue-capacity 64 &
  server_pid=$!
  # Ready once a request succeeds (the warm-up forward has run by then).
  for _ in $(seq 120); do
    "$loadtest_bin" --endpoint "http://$addr" --model pi0_tiny --cameras image --requests 1 --warmup 0 \
      >/dev/null 2>&1 && return 0
    sleep 0.5
  done
  echo "server did not come up" >&2
  exit 1
}

stop_server() {
  kill -TERM "$server_pid"
  wait "$server_pid" || true
  server_pid=""
}

load() { # label, extra args...
  local label="$1"
  shift
  "${pin_load[@]}" "$loadtest_bin" --endpoint "http://$addr" --model pi0_tiny --cameras image --images raw \
    --duration-secs 300 --label "$label" --json "$out/$label.json" "$@" >&2
}

echo "uptime before: $(uptime)"
for batching in off on; do
  if [ "$batching" = off ]; then start_server 1; else start_server 16; fi
  for clients in 1 4 16; do
    load "batch-$batching-c$clients" --concurrency "$clients" --requests "$requests" --warmup "$((clients * 2))"
  done
  stop_server
done
# Open loop on the batching server: below, near and above the batch-1 saturation rate.
start_server 16
sat="$("$python" -c 'import json,sys; print(json.load(open(sys.argv[1]))["achieved_rate"])' "$out/batch-off-c1.json")"
for factor in 0.5 1.0 2.0; do
  rate="$("$python" -c "print(round($sat * $factor, 1))")"
  load "open-x$factor" --rate "$rate" --concurrency 64 --requests "$requests" --warmup 10
done
stop_server
echo "uptime after: $(uptime)"

"$python" - "$out" <<'PY'
import json, os, sys
out = sys.argv[1]
rows = []
for name in sorted(os.listdir(out)):
    if name.endswith(".json"):
        rows.append(json.load(open(os.path.join(out, name))))
print("| run | clients / rate | throughput req/s | mean batch | latency p50 / p99 ms | inference p50 ms (per request) | overhead p50 / p99 ms | of which not queueing p50 / p99 ms |")
print("|---|---|---|---|---|---|---|---|")
for r in rows:
    load = f"{r['concurrency']} clients" if r["mode"] == "closed-loop" else f"{r['target_rate']}/s open loop"
    o, u, l = r["server_overhead"], r["server_overhead_unqueued"], r["latency"]
    inf = r["server_inference"]["p50_ms"]
    print(f"| {r['label']} | {load} | {r['achieved_rate']:.1f} | {r['mean_batch_size']:.2f} | "
          f"{l['p50_ms']:.2f} / {l['p99_ms']:.2f} | {inf:.1f} ({inf / max(r['mean_batch_size'], 1):.1f}) | "
          f"{o['p50_ms']:.3f} / {o['p99_ms']:.3f} | {u['p50_ms']:.3f} / {u['p99_ms']:.3f} |")
base = {r["label"]: r for r in rows}
if "batch-off-c1" in base and "batch-on-c16" in base:
    print(f"\nthroughput at 16 clients with batching / batch-1 at 1 client: "
          f"{base['batch-on-c16']['achieved_rate'] / base['batch-off-c1']['achieved_rate']:.2f}x")
if "batch-off-c16" in base and "batch-on-c16" in base:
    print(f"throughput at 16 clients, batching on / off: "
          f"{base['batch-on-c16']['achieved_rate'] / base['batch-off-c16']['achieved_rate']:.2f}x")
errors = {r["label"]: r["errors"] for r in rows if r["errors"]}
print(f"errors: {errors or 'none'}")
PY
