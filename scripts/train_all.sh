#!/usr/bin/env bash
# Everything behind docs/ablation.md and the shipped weights, on a 2-core CPU: two lanes of one
# thread each. Every step resumes when re-run (finished steps are skipped).
#
#   scripts/train_all.sh                 # STEPS=200 LP_STEPS=600 FT_STEPS=150 by default
#   SKIP_BUILD=1 LP_MAX_TIME=420 FT_MAX_TIME=480 scripts/train_all.sh   # data already built; time caps
#
# lane 1: ablation base, +F,M -> learned prior -> ship it -> +F,M,V continued with the learned prior
# lane 2: ablation +F, +F,M,V -> +F,M,V continued with FastDepth
# then:   ablation tables (docs/ablation.md) and export (fp16 weights, model cards, registry.json)
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
STEPS=${STEPS:-200}
LP_STEPS=${LP_STEPS:-600}
LP_MAX_TIME=${LP_MAX_TIME:-0}
FT_STEPS=${FT_STEPS:-150}
FT_MAX_TIME=${FT_MAX_TIME:-0}
export OMP_NUM_THREADS=1 MKL_NUM_THREADS=1
mkdir -p runs
[ "${SKIP_BUILD:-0}" = 1 ] || $PY scripts/build_training_data.py > runs/build_data.log 2>&1
(
  set -e
  $PY scripts/ablation.py --variants base,FM --steps "$STEPS" --no-eval
  $PY scripts/train_learned_prior.py --steps "$LP_STEPS" --max-time "$LP_MAX_TIME"
  $PY scripts/ship_weights.py prior
  $PY scripts/ship_weights.py finetune --prior learned --steps "$FT_STEPS" --max-time "$FT_MAX_TIME"
) > runs/lane1.log 2>&1 &
L1=$!
(
  set -e
  $PY scripts/ablation.py --variants F,FMV --steps "$STEPS" --no-eval
  $PY scripts/ablation.py --variants F,FMV --steps "$STEPS" --table-only > /dev/null  # evaluations are cached
  $PY scripts/ship_weights.py finetune --prior fastdepth --steps "$FT_STEPS" --max-time "$FT_MAX_TIME"
) > runs/lane2.log 2>&1 &
L2=$!
wait $L1
wait $L2
$PY scripts/ablation.py --steps "$STEPS" --table-only > runs/ablation_table.log 2>&1
$PY scripts/ship_weights.py export > runs/export.log 2>&1
echo "done: docs/ablation.md, src/monoprior/weights/"
