#!/usr/bin/env bash
# Everything behind docs/ablation.md and the shipped weights, on a 2-core CPU. Every step resumes
# when re-run (finished steps are skipped).
#
#   scripts/train_all.sh                 # SHARED_STEPS=800 STEPS=300 FT_STEPS=150 ROW=F by default
#   SKIP_BUILD=1 TRAIN_PRIOR=1 scripts/train_all.sh   # data already built; retrain the learned prior too
#
# 1. data (scripts/build_training_data.py)
# 2. the ablation: the shared first stage (base, two threads), then base, +F, +F,M, +F,M,V from it,
#    two at a time with one thread each (scripts/ablation.py)
# 3. optionally the learned prior (TRAIN_PRIOR=1; otherwise the shipped one is kept) and its export
# 4. the shipped row (ROW, default F: the best prior-using row of docs/ablation.md) continued with
#    the learned prior's maps (the self-contained default)
# 5. ablation tables (docs/ablation.md) and export: the ablation's ROW ships as the FastDepth model,
#    the continued one as the default; fp16 weights, model cards, registry.json
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
SHARED_STEPS=${SHARED_STEPS:-800}
STEPS=${STEPS:-300}
FT_STEPS=${FT_STEPS:-150}
LP_STEPS=${LP_STEPS:-600}
ROW=${ROW:-F}
export OMP_NUM_THREADS=1 MKL_NUM_THREADS=1
mkdir -p runs
[ "${SKIP_BUILD:-0}" = 1 ] || $PY scripts/build_training_data.py > runs/build_data.log 2>&1
$PY scripts/ablation.py --shared-steps "$SHARED_STEPS" --steps "$STEPS" --parallel 2 --no-eval > runs/ablation_train.log 2>&1
if [ "${TRAIN_PRIOR:-0}" = 1 ]; then
  $PY scripts/train_learned_prior.py --steps "$LP_STEPS" > runs/learned_prior.log 2>&1
  $PY scripts/ship_weights.py prior >> runs/learned_prior.log 2>&1
fi
# the learned-prior continuation beside the ablation's evaluation (one thread each)
$PY scripts/ship_weights.py finetune --prior learned --row "$ROW" --steps "$FT_STEPS" > runs/finetune_learned.log 2>&1 &
FT=$!
$PY scripts/ablation.py --shared-steps "$SHARED_STEPS" --steps "$STEPS" --table-only > runs/ablation_table.log 2>&1
wait $FT
$PY scripts/ship_weights.py export --fastdepth-source ablation --row "$ROW" > runs/export.log 2>&1
echo "done: docs/ablation.md, src/monoprior/weights/"
