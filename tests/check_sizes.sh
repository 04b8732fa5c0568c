#!/usr/bin/env bash
# Keeps the repository small: no tracked file above 4 MiB, at most 48 MiB tracked in all.
# Benchmark-size checkpoints are generated on demand (tests/bench/), never committed.
set -euo pipefail
cd "$(git rev-parse --show-toplevel)"
max_file=$((4 * 1024 * 1024))
max_total=$((48 * 1024 * 1024))
total=0
fail=0
while IFS= read -r -d '' f; do
  [ -f "$f" ] || continue
  s=$(stat -c %s "$f")
  total=$((total + s))
  if [ "$s" -gt "$max_file" ]; then
    echo "check_sizes: $f is $s bytes (limit $max_file)" >&2
    fail=1
  fi
done < <(git ls-files -z)
if [ "$total" -gt "$max_total" ]; then
  echo "check_sizes: tracked files total $total bytes (limit $max_total)" >&2
  fail=1
fi
[ "$fail" -eq 0 ] && echo "check_sizes: ok ($total bytes tracked)"
exit "$fail"
