#!/usr/bin/env bash
# Soak benchmark (docs/benchmarks.md, "Soak"): a4a-loadtest against a release build of the server
# on the embedded tiny pi0 for DURATION seconds at 80% of the capacity measured just before, with
# a share of bad requests (malformed state, over-limit image and step count, unknown model; their
# codes are checked) and a 10 s time series of latency, OK / error counts and the server's RSS.
# The server is pinned to CPU 0 with RAYON_NUM_THREADS=1, the load generator to CPU 1 (when the
# machine has two CPUs or more). JSON reports go to bench-data/soak/ (git-ignored). Loopback only.
# Usage: tests/bench/soak.sh [DURATION_SECS] [BAD_FRACTION]
# A4A_SOAK_PROFILE=dev uses the dev profile (dependencies optimised, workspace crates at
# opt-level 1) where a release build is not at hand; the report names the profile.
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
root="$(cd "$here/../.." && pwd)"
cd "$root"
duration="${1:-600}"
bad="${2:-0.1}"
out="$root/bench-data/soak"
mkdir -p "$out"
python=/root/.pyenv/versions/3.12.1/bin/python3.12
[ -x "$python" ] || python=python3

profile="${A4A_SOAK_PROFILE:-release}"
cargo build --profile "$profile" --locked --quiet -p a4a-server -p a4a-loadtest
dir="$profile"; [ "$profile" = dev ] && dir=debug
server_bin="${CARGO_TARGET_DIR:-target}/$dir/a4a-server"
loadtest_bin="${CARGO_TARGET_DIR:-target}/$dir/a4a-loadtest"
if [ "$(nproc)" -ge 2 ]; then pin_server=(taskset -c 0); pin_load=(taskset -c 1); else pin_server=(); pin_load=(); fi

free_port() { "$python" -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])'; }
addr="127.0.0.1:$(free_port)"
metrics="127.0.0.1:$(free_port)"
server_pid=""
trap '[ -n "$server_pid" ] && kill "$server_pid" 2>/dev/null || true' EXIT

RAYON_NUM_THREADS=1 RUST_LOG=warn "${pin_server[@]}" "$server_bin" serve --addr "$addr" --metrics-addr "$metrics" \
  --max-batch 1 --max-delay-ms 0 --queue-capacity 64 &
server_pid=$!
for _ in $(seq 120); do
  "$loadtest_bin" --endpoint "http://$addr" --model pi0_tiny --cameras image --requests 1 --warmup 0 \
    >/dev/null 2>&1 && break
  sleep 0.5
done

echo "profile: $profile"
echo "cpu: $(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2- | sed 's/^ //'), $(nproc) CPUs"
echo "uptime before: $(uptime)"
# Capacity: one closed-loop client (the model thread is the bottleneck at batch 1).
"${pin_load[@]}" "$loadtest_bin" --endpoint "http://$addr" --model pi0_tiny --cameras image --concurrency 1 \
  --requests 100000 --warmup 5 --duration-secs 30 --label capacity --json "$out/capacity.json" >&2
capacity="$("$python" -c 'import json,sys; print(json.load(open(sys.argv[1]))["achieved_rate"])' "$out/capacity.json")"
rate="$("$python" -c "print(round($capacity * 0.8, 2))")"
requests="$("$python" -c "print(int($rate * $duration) + 1000)")"
echo "capacity $capacity req/s; soak at $rate req/s for $duration s, bad fraction $bad"
"${pin_load[@]}" "$loadtest_bin" --endpoint "http://$addr" --model pi0_tiny --cameras image --rate "$rate" \
  --concurrency 64 --requests "$requests" --warmup 10 --duration-secs "$duration" --bad-fraction "$bad" \
  --window-secs 10 --server-pid "$server_pid" --label soak --json "$out/soak.json"
echo "uptime after: $(uptime)"
curl -s "http://$metrics/metrics" | grep -E '^a4a_(requests_total|nonfinite_outputs_total|forwards_stopped_total)' \
  > "$out/metrics.txt" || true
kill -TERM "$server_pid"
wait "$server_pid" || true
server_pid=""
