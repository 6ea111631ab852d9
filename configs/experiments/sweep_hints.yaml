# Issue "Generalise", item 2, the DoubleTake-style row: the plane sweep's kept matches (depth and
# peak-ratio confidence) enter the cost volume as hints (model/hints.py, a zero-initialised residual,
# so the run starts as the model it extends). Fine-tunes the shipped mpf-lite-learned (FMV, the learned
# prior) with the sweep run on every tuple and its hints failed as data.hint_failures says (none at all
# on a fifth of the tuples, holes, outliers, noise); the hint encoder at 20x the backbone's rate.
# Measured by scripts/estimators.py (rows hinted-network, hinted-blend) on the validation sets.
#   python -m monoprior train --config configs/experiments/sweep_hints.yaml --max-time 3000
model:
  preset: lite
  ablation: FMV
  sweep_hints: true
loss: {}
data:
  sequences: [data/train_sequences.txt]
  val_sequences: [data/val_sequences.txt]
  val_tuples_file: data/tuples_val.txt
  batch_size: 2
  val_batch_size: 2
  num_workers: 0
  prior: learned
  prior_weights: src/monoprior/weights/learned-prior-lite.safetensors
  prior_cache: data/prior_cache
optim:
  lr: 5.0e-5
  hint_lr_mult: 20.0
  max_steps: 500
  milestones: [0.7, 0.9]
trainer:
  out_dir: runs/experiments/sweep_hints
  init_weights: src/monoprior/weights/mpf-lite-learned.safetensors
  seed: 2
  accelerator: cpu
  devices: 1
  precision: 32-true
  threads: 1
  val_every_steps: 250
  val_batches: 10
  checkpoint_every_steps: 25
  log_every_steps: 10
  progress_bar: false
