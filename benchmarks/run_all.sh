#!/usr/bin/env bash
# Run every benchmark (median / p95 or p99, with the paper's figure beside it where one exists).
# Usage: bash benchmarks/run_all.sh            (after bash .ci/setup.sh)
set -uo pipefail
cd "$(dirname "$0")/.."
PY=.venv/bin/python
status=0
for b in benchmarks/bench_*.py; do
  echo "=== $b"
  $PY "$b" || { echo "!!! $b failed" >&2; status=1; }
done
exit $status
