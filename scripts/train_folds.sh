#!/usr/bin/env bash
# Train the five leave-one-scene-out checkpoints used by the benchmarks (not committed).
#   bash scripts/train_folds.sh DATA_DIR OUT_DIR [extra `reachcast train` options...]
# A fold whose checkpoint already exists is skipped, so the script can be resumed.
# REACH_FROM=BUNDLE copies that bundle's reachable sets into each fold (they depend only on dt and the
# limits, not on the data), instead of solving them again.
set -euo pipefail
data=${1:?usage: train_folds.sh DATA_DIR OUT_DIR [options]}
out=${2:?usage: train_folds.sh DATA_DIR OUT_DIR [options]}
shift 2
mkdir -p "$out"
for scene in eth hotel univ zara1 zara2; do
  if [[ -f "$out/$scene/manifest.json" ]]; then
    echo "fold $scene: $out/$scene exists, skipped"
    continue
  fi
  echo "fold $scene: training"
  reachcast train --data-dir "$data" --scene "$scene" --out "$out/$scene" --quiet "$@"
  if [[ -n "${REACH_FROM:-}" ]]; then
    reachcast brs --checkpoint "$out/$scene" --copy-from "$REACH_FROM" --default-guidance-scale 1.0
  fi
done
