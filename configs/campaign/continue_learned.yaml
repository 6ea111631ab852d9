# Campaign stage 5 (scripts/campaign.py): a continuation chunk of the shipped learned model, from the
# committed fp16 weights (or the chain's last chunk) from a reduced learning rate, decayed within the chunk; exported
# only when the validation score improves. model.ablation, trainer.init_weights and optim.max_steps
# are set by the campaign.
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
  lr: 3.0e-5
  max_steps: 400
  milestones: [0.7, 0.9]   # x0.1 at 70 %, x0.01 at 90 % of the chunk: it ends annealed, as the rows do
trainer:
  out_dir: runs/campaign/continue_learned
  seed: 2
  accelerator: cpu
  devices: 1
  precision: 32-true
  threads: 1
  val_every_steps: 200
  val_batches: 10
  checkpoint_every_steps: 25
  log_every_steps: 10
  progress_bar: false
