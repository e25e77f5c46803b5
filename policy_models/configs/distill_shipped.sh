#!/usr/bin/env bash
# Reproduce the shipped policy (policy_models/weights/roboralscan.onnx): DAgger from the planned
# teacher, both arches, 24 episodes a round, 2 Ray workers (docs/training.md, "Distillation").
#   bash policy_models/configs/distill_shipped.sh [RUN_DIR]     (≈ 40 min on the 2-core machine at load 8)
# One run folder, three schedules: the command resumes the folder each time.
set -euo pipefail
cd "$(dirname "$0")/../.."
OUT=${1:-runs/distill}
D=".venv/bin/oralscan-distill --out $OUT --episodes 24 --workers 2"
$D --rounds 2 --epochs 2 --head-epochs 0                       # rounds 0-1: the whole network
$D --rounds 5 --epochs 2 --encoder-rounds 2 --head-epochs 60   # rounds 2-4: encoder frozen, MLPs on cached features
$D --rounds 6 --epochs 3 --encoder-rounds 6 --threads 2        # round 5: the whole network again, then the MLPs
cp "$OUT/policy.onnx" policy_models/weights/roboralscan.onnx
