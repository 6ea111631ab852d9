# Issue "Generalise", item 2, first experiment: does the prior pathway respond once trained for it?
# Fine-tunes the shipped mpf-lite-learned (its ablation FMV, the learned prior) with a quarter of the
# tuples made ambiguous (sources = the keyframe, GT and prior scaled together: the prior is the only
# metric cue) beside the prior-failure tuples (the prior wrong where the views decide), and the
# fusion modules at 10x the backbone's learning rate. Measured by scripts/prior_sensitivity.py and
# the validation sets; not a shipped stage.
#   python -m monoprior train --config configs/experiments/prior_pathway.yaml --max-time 2400
model:
  preset: lite
  ablation: FMV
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
  ambiguous_tuples: {prob: 0.25, scale_range: [0.8, 1.25]}
optim:
  lr: 5.0e-5
  fusion_lr_mult: 10.0
  max_steps: 500
  milestones: [0.7, 0.9]
trainer:
  out_dir: runs/experiments/prior_pathway
  init_weights: src/monoprior/weights/mpf-lite-learned.safetensors
  seed: 2
  accelerator: cpu
  devices: 1
  precision: 32-true
  threads: 2
  val_every_steps: 250
  val_batches: 10
  checkpoint_every_steps: 25
  log_every_steps: 10
  progress_bar: false
