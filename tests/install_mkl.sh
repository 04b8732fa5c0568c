#!/usr/bin/env bash
# Installs the oneMKL runtime that the `mkl` GEMM path opens at run time (models/src/nn/gemm/
# mkl.rs; chosen on AMX hosts), from the PyPI wheel, into a prefix outside the clone
# ($A4A_MKL_PREFIX, default ~/.cache/a4a/mkl: lib/libmkl_rt.so.3 is where the server looks
# without A4A_MKL_LIB). Only the libraries a sequential BF16 GEMM needs are kept (~450 MB of
# the wheel's 720). Then, unless --install-only, runs the GEMM unit tests and the BF16 parity
# fixtures with the path forced, so that the AMX hosts' path is proven numerically on any
# AVX-512 host (MKL's BF16 GEMM is slow on CPUs without AMX; it is only chosen where AMX is).
#   bash tests/install_mkl.sh [--install-only]
set -euo pipefail
cd "$(dirname "$0")/.."
VERSION=2026.2.2
PREFIX=${A4A_MKL_PREFIX:-$HOME/.cache/a4a/mkl}
LIB=$PREFIX/lib
if [ "$(cat "$PREFIX/VERSION" 2>/dev/null)" != "$VERSION" ]; then
  tmp=$(mktemp -d)
  trap 'rm -rf "$tmp"' EXIT
  python3 -m pip download --quiet --no-deps --only-binary :all: "mkl==$VERSION" -d "$tmp"
  rm -rf "$PREFIX" && mkdir -p "$LIB"
  # The dispatcher, the core, the sequential layer, the LP64 interface and the per-CPU kernels.
  python3 - "$tmp"/mkl-"$VERSION"-*.whl "$LIB" <<'EOF'
import re, sys, zipfile, os
wheel, out = sys.argv[1], sys.argv[2]
keep = re.compile(r"/lib/libmkl_(rt|core|sequential|intel_lp64|def|mc3|avx2|avx512|avx10)\.so\.\d+$")
with zipfile.ZipFile(wheel) as z:
    for name in z.namelist():
        if keep.search(name):
            with z.open(name) as src, open(os.path.join(out, os.path.basename(name)), "wb") as dst:
                dst.write(src.read())
EOF
  echo "$VERSION" >"$PREFIX/VERSION"
fi
echo "install_mkl: $LIB ($(du -sh "$LIB" | cut -f1))"
[ "${1:-}" = "--install-only" ] && exit 0
# MKL opens its per-CPU kernels by name from the loader path.
export LD_LIBRARY_PATH=$LIB${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}
export A4A_MKL_LIB=$LIB/libmkl_rt.so.3
cargo test --locked -p a4a-models --lib -- nn::gemm nn::linear
A4A_GEMM=mkl cargo test --locked -p a4a-models --test pi0_bf16 --test openvla_bf16
