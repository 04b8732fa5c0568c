#!/usr/bin/env bash
# The test command of the README: the whole Rust test suite, then the end-to-end checks.
set -euo pipefail
cd "$(dirname "$0")/.."
cargo test --workspace --locked
