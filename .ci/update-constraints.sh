#!/usr/bin/env bash
# Rewrite constraints.txt from the tested .venv: run after changing a dependency in pyproject.toml
# (install it into .venv, run the suite, then this), and commit both files together.
set -euo pipefail
cd "$(dirname "$0")/.."
{
  echo "# Exact versions the suite was last run with (pip constraints, used by .ci/setup.sh)."
  echo "# Regenerate with: bash .ci/update-constraints.sh"
  .venv/bin/python -m pip freeze --exclude-editable 2>/dev/null \
    | grep -v '^oralscan' | sed -E 's/^torch==([0-9.]+)\+cpu$/torch==\1/'
} > constraints.txt
echo "[constraints] $(grep -vc '^#' constraints.txt) pins written to constraints.txt"
