# Shipped full model (+F,M,V) for the 'learned' prior: scripts/ship_weights.py finetune --prior learned
# continues from the ablation's +F,M,V weights (runs/ablation/FMV/weights.safetensors) on the same
# data with the learned prior maps, then 'scripts/ship_weights.py export' evaluates it and ships it.
model:
  preset: lite
  ablation: FMV
loss: {}
data:
  sequences: [data/train_sequences.txt]
  val_sequences: []
  val_fraction: 0.0
  batch_size: 2
  num_workers: 0
  prior: learned
  prior_weights: src/monoprior/weights/learned-prior-lite.safetensors
  prior_cache: data/prior_cache
optim:
  lr: 1.0e-4
  max_steps: 150
  milestones: [0.636363636, 0.727272727]
trainer:
  out_dir: runs/ship/learned
  seed: 1
  accelerator: cpu
  devices: 1
  precision: 32-true
  threads: 1
  val_every_steps: 1000000
  checkpoint_every_steps: 20
  log_every_steps: 5
  progress_bar: false
