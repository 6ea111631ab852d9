# The shared first stage of the Table 6 ablation: the base model (SimpleRecon, no prior) trained on
# the ablation's data at a constant learning rate. Every row (base, +F, +F,M, +F,M,V) starts its own
# stage from these weights (trainer.init_weights; tensors that a row adds keep their seeded
# initialisation, and the zero-initialised Fusion MLP starts as the base model), so each row's total
# is these steps + its own steps on the same data. Like SimpleRecon's ImageNet initialisation, but
# made by this project from its own data. Run by: python scripts/ablation.py
model:
  preset: lite
  ablation: base
loss: {}
data:
  sequences: [data/train_sequences.txt]
  val_sequences: []
  val_fraction: 0.0
  batch_size: 2
  num_workers: 0
  prior: none
optim:
  lr: 2.0e-4
  max_steps: 800           # scripts/ablation.py --shared-steps overrides it
  milestones: []           # constant: the rows' own stages decay
trainer:
  out_dir: runs/ablation/shared
  seed: 0
  accelerator: cpu
  devices: 1
  precision: 32-true
  threads: 2               # runs alone, before the rows
  val_every_steps: 1000000
  checkpoint_every_steps: 20
  log_every_steps: 5
  progress_bar: false
