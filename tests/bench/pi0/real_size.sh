#!/usr/bin/env bash
# π0 / π0.5 at real size in BF16, a4a against lerobot 0.6.1, in one run (docs/benchmarks.md,
# "π0 at real size, BF16"). Per model: generates the checkpoint into bench-data/pi0_real/
# (git-ignored; gen_real_size.py), then, one process at a time (lerobot builds its model in F32
# before casting, ~16 GB for π0), on the same inputs and thread count:
#   a4a      `a4a-server bench --dtype bf16` at each batch size, A4A_GEMM=auto (the packed BF16
#            GEMM) and A4A_GEMM=portable (candle's matmul, both operands widened to F32 per call);
#            `--dtype f32` once at batch 1
#   lerobot  preprocessor -> predict_action_chunk(noise) -> postprocessor, dtype="bfloat16"
#   parity   `a4a-server predict --dtype bf16` at batch 1 against lerobot's actions
#   split    a4a BF16 at batch 1 with one denoising step instead of ten: the prefix (SigLIP +
#            PaliGemma) against the expert steps; `--profile` adds a `perf` profile of that run
# and prints the host (CPU model, features, GEMM path; gemm_bench's rates), `uptime` before and
# after, and the table (real_size.py table).
#   bash tests/bench/pi0/real_size.sh [--kinds pi0,pi05] [--threads 2] [--iters 2]
#        [--batches 1,4] [--portable-batches 1,4] [--lerobot-batches 1,4] [--no-f32] [--no-parity]
#        [--no-split] [--profile] [--interleave N]
# --interleave N replaces the one-after-the-other runs by N interleaved rounds per batch size of
# --batches (real_size.py lerobot --pairs): one lerobot chunk, then one a4a bench process (a
# warm-up chunk and a timed one), the policy staying loaded; for hosts whose speed drifts.
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
root="$(cd "$here/../../.." && pwd)"
kinds=pi0 threads=2 iters=2 batches=1,4 portable=1,4 lerobot=1,4 f32=1 parity=1 split=1 profile=0 interleave=0
while [ $# -gt 0 ]; do
  case "$1" in
    --kinds) kinds="$2"; shift ;;
    --threads) threads="$2"; shift ;;
    --iters) iters="$2"; shift ;;
    --batches) batches="$2"; shift ;;
    --portable-batches) portable="$2"; shift ;;
    --lerobot-batches) lerobot="$2"; shift ;;
    --no-f32) f32=0 ;;
    --no-parity) parity=0 ;;
    --no-split) split=0 ;;
    --profile) profile=1 ;;
    --interleave) interleave="$2"; shift ;;
    *) echo "unknown argument $1" >&2; exit 2 ;;
  esac
  shift
done
python="${A4A_PYTHON312:-/root/.pyenv/versions/3.12.1/bin/python3.12}"
venv="${A4A_VENV_DIR:-$HOME/.cache/a4a}/pi0-lerobot"
if ! "$venv/bin/python" -c 'import lerobot, sys; sys.exit(lerobot.__version__ != "0.6.1")' 2>/dev/null; then
  [ -x "$venv/bin/python" ] || "$python" -m venv "$venv"
  nice -n 10 "$venv/bin/pip" install --quiet -r "$root/tests/parity/pi0/requirements.txt"
fi
(cd "$root" && nice -n 10 cargo build --release -p a4a-server && nice -n 10 cargo build --release -p a4a-models --example gemm_bench)
exe="$root/target/release/a4a-server"
py="$venv/bin/python"
helper="$here/real_size.py"
out="$root/bench-data/pi0_real"
mkdir -p "$out"
export RAYON_NUM_THREADS="$threads" OMP_NUM_THREADS="$threads" MKL_NUM_THREADS="$threads" RUST_LOG=warn

# One real-size model process at a time on this machine, whoever starts it.
exec 9>"${A4A_BIG_MEMORY_LOCK:-/tmp/a4a-big-memory.lock}"
flock 9

# Waits until the kernel reports $1 GB available (other work shares the machine).
need_memory() {
  local gb="$1" i=0 avail
  while :; do
    avail=$(awk '/MemAvailable/ {print int($2 / 1048576)}' /proc/meminfo)
    [ "$avail" -ge "$gb" ] && return 0
    [ $i -eq 0 ] && echo "waiting for ${gb} GB of available memory (${avail} GB now)"
    i=$((i + 1))
    [ $i -gt 120 ] && { echo "still only ${avail} GB available: giving up" >&2; return 1; }
    sleep 10
  done
}

# Runs a command under /usr/bin/time and prints its wall, CPU and peak-RSS line to stderr.
timed() { /usr/bin/time -f "  [%e s wall, %U s user, %S s system, %M kB max RSS, load $(cut -d' ' -f1-3 /proc/loadavg)]" "$@"; }

echo "== host"
date -u +"%Y-%m-%d %H:%M:%S UTC"
uptime
grep -m1 'model name' /proc/cpuinfo
echo "avx512/amx flags: $(grep -m1 '^flags' /proc/cpuinfo | tr ' ' '\n' | grep -E '^(avx512|amx)' | tr '\n' ' ')"
free -g | head -2
echo "threads: $threads (RAYON_NUM_THREADS = torch.set_num_threads)"
echo "== gemm_bench (BF16 linear layers of these checkpoints, every path; best of 3)"
gemm_out=$(RAYON_NUM_THREADS="$threads" timed "$root/target/release/examples/gemm_bench" 3)
echo "$gemm_out"
path=$(sed -n '1s/.*gemm: \([a-z0-9]*\).*/\1/p' <<<"$gemm_out")
peak=$( (grep -o "bf16 $path *[0-9.]* ms *[0-9]* GF/s" <<<"$gemm_out" || true) | awk '{print $(NF-1)}' | sort -n | tail -1)
echo "host GEMM peak: ${peak} GFLOP/s (best BF16 rate of the $path path over the shapes above)"

for kind in ${kinds//,/ }; do
  model="$out/$kind"
  results="$out/results-$kind.jsonl"
  : >"$results"
  echo "== $kind: checkpoint"
  if [ ! -f "$model/model.safetensors" ]; then
    timed nice -n 10 "$py" "$here/gen_real_size.py" "$kind" "$model"
  fi
  du -sb "$model" | awk '{printf "%s on disk: %.2f GB = %.2f GiB\n", $2, $1 / 1e9, $1 / 1073741824}'
  all_batches=$(echo "$batches,$portable,$lerobot,1" | tr ',' '\n' | grep . | sort -nu | tr '\n' ' ')
  "$py" "$helper" inputs "$out" $all_batches >/dev/null

  if [ "$interleave" -gt 0 ]; then
    for b in ${batches//,/ }; do
      need_memory 19
      echo "-- interleaved: lerobot $kind bfloat16 and a4a bf16, batch $b, $interleave rounds ($(uptime | sed 's/.*load/load/'))"
      timed "$py" "$helper" lerobot --kind "$kind" --model "$model" --inputs "$out/in_b$b.safetensors" \
        --dtype bfloat16 --iters 1 --warmup 1 --threads "$threads" --pairs "$interleave" \
        --a4a "$exe bench --model $model --inputs $out/in_b$b.safetensors --dtype bf16 --iters 1 --warmup 1" \
        | grep '^{' | tee -a "$results"
    done
    continue
  fi
  a4a() {  # gemm dtype batch
    need_memory $([ "$2" = f32 ] && echo 15 || echo 10)
    echo "-- a4a $kind dtype $2 A4A_GEMM=$1 batch $3 ($(uptime | sed 's/.*load/load/'))"
    A4A_GEMM="$1" timed "$exe" bench --model "$model" --inputs "$out/in_b$3.safetensors" --dtype "$2" \
      --iters "$iters" --warmup 1 | "$py" "$helper" tag side=a4a kind="$kind" gemm_env="$1" | tee -a "$results"
  }
  for b in ${batches//,/ }; do a4a auto bf16 "$b"; done
  for b in ${portable//,/ }; do a4a portable bf16 "$b"; done
  [ "$f32" = 1 ] && a4a auto f32 1
  for b in ${lerobot//,/ }; do
    need_memory 18
    echo "-- lerobot $kind dtype bfloat16 batch $b ($(uptime | sed 's/.*load/load/'))"
    timed "$py" "$helper" lerobot --kind "$kind" --model "$model" --inputs "$out/in_b$b.safetensors" \
      --dtype bfloat16 --iters "$iters" --warmup 1 --threads "$threads" --actions "$out/lerobot-$kind-b$b.safetensors" \
      | grep '^{' | tee -a "$results"
  done
  if [ "$parity" = 1 ] && [ -f "$out/lerobot-$kind-b1.safetensors" ]; then
    need_memory 10
    echo "-- parity: a4a predict --dtype bf16 batch 1 against lerobot bfloat16"
    A4A_GEMM=auto timed "$exe" predict --model "$model" --inputs "$out/in_b1.safetensors" --dtype bf16 \
      --out "$out/a4a-$kind-b1.safetensors" >/dev/null
    "$py" "$helper" compare "$out/a4a-$kind-b1.safetensors" "$out/lerobot-$kind-b1.safetensors"
  fi
  if [ "$split" = 1 ]; then
    need_memory 10
    echo "-- split: a4a $kind bf16 batch 1, --num-steps 1 (against the 10-step row above)"
    prof=()
    [ "$profile" = 1 ] && prof=(perf record -F 97 -o "$out/perf-$kind.data" --)
    A4A_GEMM=auto timed "${prof[@]}" "$exe" bench --model "$model" --inputs "$out/in_b1.safetensors" --dtype bf16 \
      --iters "$iters" --warmup 1 --num-steps 1 | "$py" "$helper" tag side=a4a-1-step kind="$kind" >"$out/split-$kind.json"
    cat "$out/split-$kind.json"
    jq -rs '(map(select(.side == "a4a" and .batch == 1 and .dtype == "bf16" and .gemm_env == "auto"))[0].min_s) as $t10
      | (map(select(.side == "a4a-1-step"))[0]) as $s | $s.min_s as $t1 | (($t10 - $t1) / 9) as $step
      | "best of \($s.iters): 10 steps \($t10 * 100 | round / 100) s, 1 step \($t1 * 100 | round / 100) s:"
        + " one expert step \($step * 1000 | round / 1000) s (x10 = \($step * 1000 | round / 100) s),"
        + " prefix (prepare + SigLIP + PaliGemma) \(($t1 - $step) * 100 | round / 100) s"' \
      "$results" "$out/split-$kind.json"
    if [ "$profile" = 1 ]; then
      perf report -i "$out/perf-$kind.data" --no-children --sort dso,symbol --percent-limit 1.5 --stdio 2>/dev/null \
        | grep -v '^#' | grep . | head -25
    fi
  fi
  echo "== $kind: table"
  "$py" "$helper" table "$results" --model "$model" ${peak:+--peak-gflops "$peak"}
done
date -u +"%Y-%m-%d %H:%M:%S UTC"
uptime
