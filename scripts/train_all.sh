#!/usr/bin/env bash
# Everything behind the shipped weights and docs/ablation.md, on a 2-core CPU. Every step resumes
# when re-run (finished steps are skipped); docs/training.md explains the stages.
#
#   scripts/train_all.sh                       # HOURS=3 by default
#   SKIP_BUILD=1 TRAIN_PRIOR=1 scripts/train_all.sh
#
# 1. data (scripts/build_training_data.py)
# 2. optionally the learned prior (TRAIN_PRIOR=1; otherwise the shipped one is kept) and its export
# 3. the campaign (scripts/campaign.py): shared stage, the four Table 6 rows, selection, the
#    learned-prior model, continuation chunks; exports only what improves validation
# 4. the tables of docs/ablation.md
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
HOURS=${HOURS:-3}
LP_STEPS=${LP_STEPS:-1200}
export OMP_NUM_THREADS=1 MKL_NUM_THREADS=1
mkdir -p runs
[ "${SKIP_BUILD:-0}" = 1 ] || $PY scripts/build_training_data.py > runs/build_data.log 2>&1
if [ "${TRAIN_PRIOR:-0}" = 1 ]; then
  $PY scripts/train_learned_prior.py --steps "$LP_STEPS" --out runs/learned_prior > runs/learned_prior.log 2>&1
  $PY scripts/ship_weights.py prior --src runs/learned_prior/learned_prior.safetensors >> runs/learned_prior.log 2>&1
fi
$PY scripts/campaign.py --hours "$HOURS" >> runs/campaign.log 2>&1
$PY scripts/campaign.py --tables > runs/tables.log 2>&1
echo "done: docs/ablation.md, src/monoprior/weights/"
