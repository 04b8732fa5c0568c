#!/usr/bin/env bash
# The test command of the README: the whole Rust test suite (CI then runs tests/e2e.sh).
set -euo pipefail
cd "$(dirname "$0")/.."
cargo test --workspace --locked
