# Paper Table 6 row "FMV" on this machine's data (configs/data_split.json, built by
# scripts/build_training_data.py). All four rows share data, seed, schedule and step budget; only
# model.ablation differs (and base, which fuses no prior, does not load the prior maps). Every row
# starts from the shared first stage (configs/ablation/shared.yaml, trainer.init_weights).
# Run all four and evaluate them with: python scripts/ablation.py
model:
  preset: lite
  ablation: FMV
loss: {}
data:
  sequences: [data/train_sequences.txt]
  val_sequences: []
  val_fraction: 0.0        # validation is scripts/ablation.py's evaluation on the held-out sets
  batch_size: 2
  num_workers: 0
  prior: fastdepth
  prior_weights: ../shared/models/fast_depth_224.tflite
  prior_cache: data/prior_cache
optim:
  lr: 2.0e-4
  max_steps: 300           # this row's own stage; scripts/ablation.py --steps overrides it for all four
  milestones: [0.7, 0.9]   # x0.1 at 70 %, x0.01 at 90 % of the row's own steps
trainer:
  out_dir: runs/ablation/FMV
  seed: 0
  init_weights: runs/ablation/shared/weights.safetensors
  accelerator: cpu
  devices: 1
  precision: 32-true
  threads: 1
  val_every_steps: 1000000
  checkpoint_every_steps: 20
  log_every_steps: 5
  progress_bar: false
