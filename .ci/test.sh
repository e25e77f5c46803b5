#!/usr/bin/env bash
# Set up (idempotent) and run the test suite. Extra arguments go to pytest (e.g. --runslow).
set -uo pipefail
cd "$(dirname "$0")/.."
bash .ci/setup.sh || exit 1
.venv/bin/python -m pytest "$@"
rc=$?
# pytest exits 5 when it collected no tests: that is a failure of the suite, not a pass.
if [ "$rc" -eq 5 ]; then echo "[test] error: no tests were collected" >&2; exit 1; fi
exit "$rc"
