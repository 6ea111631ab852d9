# Campaign stage 2 (scripts/campaign.py), Table 6 row "base" at 256x192. All four rows start from the
# shared stage (trainer.init_weights, set by the campaign), with the same data, seed, schedule and
# own budget; tensors a row adds start as the identity (zero-initialised Fusion MLP and fusion-volume
# projection), so they differ only in what the paper ablates.
model:
  preset: lite
  ablation: base
loss:                      # SimpleRecon's objective (LossConfig.simplerecon()): its normals loss, no MPF Sobel
  normal_weight: 0.0       # normal loss; the virtual-plane term follows model.ablation (off for base)
  sr_normal_weight: 1.0
data:
  sequences: [data/train_sequences.txt]
  val_sequences: [data/val_sequences.txt]
  val_tuples_file: data/tuples_val.txt
  batch_size: 2
  val_batch_size: 2
  num_workers: 0
  prior: none
  prior_weights: ../shared/models/fast_depth_224.tflite
  prior_cache: data/prior_cache
optim:
  lr: 1.0e-4
  max_steps: 500
  milestones: [0.7, 0.9]   # x0.1 at 70 %, x0.01 at 90 % of the row's own steps
trainer:
  out_dir: runs/campaign/base
  seed: 0
  accelerator: cpu
  devices: 1
  precision: 32-true
  threads: 1
  val_every_steps: 250
  val_batches: 10
  checkpoint_every_steps: 25
  log_every_steps: 10
  progress_bar: false
