#!/usr/bin/env bash
# Proves that `a4a-server --features cuda` compiles and links on a machine with no GPU and no
# system CUDA, and that the binary refuses `--device cuda:0` there with a one-line error.
#
# CUDA 13.0 (the driver generation of the H100/H200 machines the build targets) comes from
# NVIDIA's pip wheels, installed once into a prefix outside the clone ($A4A_CUDA_WHEELS, ~1.2 GB).
# No wheel ships the driver library, so a generated stand-in satisfies the linker. The build uses
# the test build's target dir and dev profile (dependencies are opt-level 3 there): only the
# crates whose features change recompile, and candle-kernels' nvcc outputs stay cached in its
# OUT_DIR for the next run. docs/gpu.md describes the binary this produces and how to run it.
set -euo pipefail
cd "$(dirname "$0")/.."

PREFIX=${A4A_CUDA_WHEELS:-$HOME/.cache/a4a/cuda-13.0}
CU=$PREFIX/nvidia/cu13
TARGET=${CARGO_TARGET_DIR:-target}
if [ ! -x "$CU/bin/nvcc" ] || [ ! -x "$CU/nvvm/bin/cicc" ] || [ ! -f "$CU/include/cublas_v2.h" ]; then
  python3 -m pip install --quiet --no-deps --upgrade --target "$PREFIX" \
    nvidia-cuda-nvcc==13.0.88 nvidia-nvvm==13.0.88 nvidia-cuda-crt==13.0.88 \
    nvidia-cuda-runtime==13.0.96 nvidia-cuda-cccl==13.0.85 nvidia-cuda-nvrtc==13.0.88 \
    nvidia-curand==10.4.0.35 nvidia-cublas==13.0.2.14
fi
# The wheels ship only versioned sonames; `-lcublas` and the others need the plain names.
for l in cudart.so.13 cublas.so.13 cublasLt.so.13 curand.so.10 nvrtc.so.13; do
  ln -sf "lib$l" "$CU/lib/lib${l%%.so*}.so"
done

# cudarc links the driver by name (candle-core selects its `dynamic-linking`), so the linker needs
# a library defining every entry point cudarc declares. Each one answers CUDA_ERROR_NO_DEVICE
# (100). It lives in lib/stubs, which only the link step searches: it must never be on the
# loader path of a machine with a GPU.
STUB=$CU/lib/stubs/libcuda.so
cudarc=$(cargo metadata --format-version 1 --locked --features a4a-server/cuda |
  python3 -c 'import json, os, sys
m = json.load(sys.stdin)
print(next(os.path.dirname(p["manifest_path"]) for p in m["packages"] if p["name"] == "cudarc"))')
if [ ! -f "$STUB" ] || [ "$cudarc/src/driver/sys/mod.rs" -nt "$STUB" ]; then
  mkdir -p "$CU/lib/stubs"
  grep -ho 'load::<_F>("cu[A-Za-z0-9_]*")' "$cudarc/src/driver/sys/mod.rs" |
    sed 's/.*("\(.*\)")/int \1(void) { return 100; }/' | sort -u > "$CU/lib/stubs/libcuda_stub.c"
  [ -s "$CU/lib/stubs/libcuda_stub.c" ] || { echo "cuda_build: no driver entry points found in $cudarc" >&2; exit 1; }
  cc -shared -fPIC -O1 -Wl,-soname,libcuda.so.1 -o "$STUB" "$CU/lib/stubs/libcuda_stub.c"
fi

export CUDA_ROOT=$CU        # cudarc's link search: $CUDA_ROOT/lib and lib/stubs
export NVCC=$CU/bin/nvcc    # candle-kernels (cudaforge)
export PATH=$CU/bin:$PATH   # cudarc's build script runs `nvcc --version` to pick its bindings
export CUDA_COMPUTE_CAP=${CUDA_COMPUTE_CAP:-90}  # no nvidia-smi here; 90 becomes sm_90a (H100/H200)
export CUDAFORGE_THREADS=${CUDAFORGE_THREADS:-$(nproc)}  # cudaforge's default is half the cores

start=$SECONDS
cargo build --locked -p a4a-server --features cuda
# The CUDA binary replaced the CPU one in $TARGET/debug: keep it apart, then relink the CPU one.
mkdir -p "$TARGET/cuda"
cp "$TARGET/debug/a4a-server" "$TARGET/cuda/a4a-server"
cargo build --locked -p a4a-server
bin=$TARGET/cuda/a4a-server
echo "cuda_build: built $bin in $((SECONDS - start)) s"
readelf -d "$bin" | grep NEEDED
readelf -d "$bin" | grep -q 'NEEDED.*libcuda\.so\.1' || { echo "cuda_build: $bin does not link libcuda" >&2; exit 1; }

# Without a GPU the binary starts only with the CUDA libraries and some libcuda.so.1 on the
# loader path: the stub, here. It must refuse cuda:0 in one line, backtraces enabled or not.
rt=$(mktemp -d)
trap 'rm -rf "$rt"' EXIT
ln -s "$STUB" "$rt/libcuda.so.1"
set +e
LD_LIBRARY_PATH=$CU/lib:$rt RUST_BACKTRACE=1 RUST_LOG=off timeout 60 \
  "$bin" serve --no-metrics --addr 127.0.0.1:0 --device cuda:0 >"$rt/out" 2>&1
rc=$?
set -e
cat "$rt/out"
[ "$rc" -eq 1 ] || { echo "cuda_build: expected exit status 1, got $rc" >&2; exit 1; }
[ "$(wc -l <"$rt/out")" -eq 1 ] || { echo "cuda_build: expected a one-line error" >&2; exit 1; }
grep -q '^Error: device "cuda:0": .*CUDA_ERROR_NO_DEVICE' "$rt/out" ||
  { echo "cuda_build: unexpected error text" >&2; exit 1; }
# The CPU device still works in this build: the embedded models load, warm up and serve.
LD_LIBRARY_PATH=$CU/lib:$rt RUST_LOG=info NO_COLOR=1 \
  "$bin" serve --no-metrics --addr 127.0.0.1:0 --device cpu >"$rt/cpu" 2>&1 &
pid=$!
for _ in $(seq 240); do
  [ "$(grep -c 'warm-up forward done' "$rt/cpu")" -ge 2 ] && break
  kill -0 "$pid" 2>/dev/null || break
  sleep 0.5
done
kill -TERM "$pid" 2>/dev/null || true
wait "$pid" || true
[ "$(grep -c 'warm-up forward done' "$rt/cpu")" -ge 2 ] || { cat "$rt/cpu"; echo "cuda_build: CPU serving failed" >&2; exit 1; }
echo "cuda_build: OK (cuda:0 without a GPU refused in one line; cpu serves)"
