# Issue "Generalise", item 2: the plane-sweep hint network (configs/experiments/sweep_hints.yaml, 500
# steps) continued 500 steps with half of the tuples' scenes scaled by a log-uniform 0.6-1.6 (poses,
# GT and prior together, data.scene_scale): the same pictures at another metric size, so the metric
# scale can no longer come from appearance, only from the poses (the cost volume and the hints) or
# the prior. Measured by scripts/estimators.py (rows hinted-*) on the validation sets.
#   python -m monoprior train --config configs/experiments/sweep_hints_scale.yaml --max-time 3000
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
  scene_scale: {prob: 0.5, scale_range: [0.6, 1.6]}
optim:
  lr: 5.0e-5
  hint_lr_mult: 20.0
  max_steps: 500
  milestones: [0.7, 0.9]
trainer:
  out_dir: runs/experiments/sweep_hints_scale
  init_weights: runs/experiments/sweep_hints/weights.safetensors
  seed: 3
  accelerator: cpu
  devices: 1
  precision: 32-true
  threads: 2
  val_every_steps: 250
  val_batches: 10
  checkpoint_every_steps: 25
  log_every_steps: 10
  progress_bar: false
