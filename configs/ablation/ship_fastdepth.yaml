# Shipped model (the ablation row of --row, default +F) for the 'fastdepth' prior: scripts/ship_weights.py finetune --prior fastdepth
# continues from the ablation row's weights (runs/ablation/ROW/weights.safetensors) on the same
# data with the fastdepth prior maps, then 'scripts/ship_weights.py export' evaluates it and ships it.
model:
  preset: lite
  ablation: F                # scripts/ship_weights.py --row sets it (default F)
loss: {}
data:
  sequences: [data/train_sequences.txt]
  val_sequences: []
  val_fraction: 0.0
  batch_size: 2
  num_workers: 0
  prior: fastdepth
  prior_weights: ../shared/models/fast_depth_224.tflite
  prior_cache: data/prior_cache
optim:
  lr: 1.0e-4
  max_steps: 150
  milestones: [0.7, 0.9]
trainer:
  out_dir: runs/ship/fastdepth
  seed: 1
  accelerator: cpu
  devices: 1
  precision: 32-true
  threads: 1
  val_every_steps: 1000000
  checkpoint_every_steps: 20
  log_every_steps: 5
  progress_bar: false
