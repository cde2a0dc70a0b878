#!/usr/bin/env bash
# Reproduce the shipped x4-c32 model from scratch, then evaluate and ship it.
#   tools/train/reproduce.sh [PYTHON]
# Resumable: rerun after an interruption and training continues from the last checkpoint.
# The recipe is the Table 1 retrain's (tools/train/train_table1.sh x4; MODEL_CARD.md): the
# version-2 x4 graph, the whole-image matching loss on real-photo and texture pairs, Adam,
# 4 000 iterations, lr 1e-3 ÷5 at 3 300 and 3 700. About 11 h on one core of a 2-core CPU.
set -euo pipefail
PY="${1:-python3}"
cd "$(dirname "$0")/../.."
sh tools/train/train_table1.sh x4 "$PY"
tools/scripts/ship-model.sh tools/train/runs/x4-c32-v2/checkpoint-4000.pt autoscaler-x4-c32 "$PY"
