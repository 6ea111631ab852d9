# Campaign stage 4 (scripts/campaign.py): the selected row (model.ablation and trainer.init_weights
# set by the campaign) continued with the project's own learned prior, the self-contained default.
model:
  preset: lite
  ablation: F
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
  lr: 1.0e-4
  max_steps: 250
  milestones: [0.7, 0.9]
trainer:
  out_dir: runs/campaign/learned
  seed: 1
  accelerator: cpu
  devices: 1
  precision: 32-true
  threads: 1
  val_every_steps: 150
  val_batches: 10
  checkpoint_every_steps: 25
  log_every_steps: 10
  progress_bar: false
