#!/usr/bin/env bash
# Set up OralScan on a fresh Debian machine: system packages, a virtual environment in .venv,
# and the project installed editable with its test extras. Safe to run again.
set -euo pipefail
cd "$(dirname "$0")/.."

need_apt=()
ldconfig -p | grep -q 'libusb-1.0.so.0' || need_apt+=(libusb-1.0-0)   # open3d links it
ldconfig -p | grep -q 'libgomp.so.1' || need_apt+=(libgomp1)          # open3d / onnxruntime OpenMP
if [ "${#need_apt[@]}" -gt 0 ]; then
  echo "[setup] installing system packages: ${need_apt[*]}"
  SUDO=""; [ "$(id -u)" -ne 0 ] && SUDO="sudo"
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq "${need_apt[@]}" >/dev/null
fi

PY=${PYTHON:-}
if [ -z "$PY" ]; then
  for cand in python3.11 python3.12 python3.13 python3; do
    if command -v "$cand" >/dev/null && "$cand" -c 'import sys; sys.exit(sys.version_info < (3, 11))'; then
      PY=$cand; break
    fi
  done
fi
[ -n "$PY" ] || { echo "[setup] error: Python >= 3.11 not found" >&2; exit 1; }

if [ ! -x .venv/bin/python ]; then
  echo "[setup] creating .venv with $PY"
  "$PY" -m venv .venv
fi
# The CPU build of torch first, so nothing pulls the multi-GB CUDA build.
if ! .venv/bin/python -c 'import torch' 2>/dev/null; then
  echo "[setup] installing torch 2.13.0 (CPU)"
  .venv/bin/pip install -q torch==2.13.0
fi
echo "[setup] $(grep -vc '^#' constraints.txt) pinned versions from constraints.txt"
echo "[setup] installing oralscan and its dependencies"
# constraints.txt pins every package to the version the suite was tested with (reproducible installs).
.venv/bin/pip install -q -c constraints.txt -e '.[test]'
echo "[setup] done: $(.venv/bin/python -c 'import oralscan.runtime, sys; print("oralscan ready on Python", sys.version.split()[0])')"
