#!/usr/bin/env bash
# Set up (idempotent) and run the test suite. Extra arguments go to pytest (e.g. --runslow).
set -uo pipefail
cd "$(dirname "$0")/.."
bash .ci/setup.sh || exit 1
# A hang must fail the run, not outlast CI's budget: each test of the default run gets 600 s
# (pytest-timeout), and the whole run 75 minutes.
per_test=(--timeout=600)
case " $* " in *" --runslow "*|*" --timeout"*) per_test=() ;; esac
timeout --kill-after=60 4500 .venv/bin/python -m pytest "${per_test[@]}" "$@"
rc=$?
# pytest exits 5 when it collected no tests: that is a failure of the suite, not a pass.
if [ "$rc" -eq 124 ]; then echo "[test] error: the suite ran past 75 minutes and was stopped" >&2; fi
if [ "$rc" -eq 5 ]; then echo "[test] error: no tests were collected" >&2; exit 1; fi
exit "$rc"
