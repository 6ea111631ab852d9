# Issue "Generalise", item 2: the prior pathway again, now on the shipped hint + scene-scale network
# (mpf-lite-learned). The first try (prior_pathway.yaml: fusion modules at 10x) grew the Fusion MLP's
# last layer from 0.010 to 0.033 mean |w| and moved the depth by 0.2 % for a 20 % prior change: the
# residual stayed far smaller than the matching scores. At 100x this run diverged (every loss non-finite
# from step ~340, validation AbsRel 0.41 at step 250 vs 0.25 for the shipped run). Here the fusion
# modules learn at 30x, a fifth
# of the tuples are ambiguous (every source = the keyframe, GT and prior scaled together: only the
# prior gives the scale) and half of the rest keep the scene-scale augmentation, so the prior stays a
# correct metric cue in training while the prior-failure tuples teach ignoring it where views decide.
# Measured by scripts/prior_sensitivity.py and scripts/estimators.py on the validation sets.
#   python -m monoprior train --config configs/experiments/prior_gain.yaml --max-time 3600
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
  ambiguous_tuples: {prob: 0.2, scale_range: [0.8, 1.25]}
optim:
  lr: 5.0e-5
  fusion_lr_mult: 30.0
  hint_lr_mult: 20.0
  max_steps: 500
  milestones: [0.7, 0.9]
trainer:
  out_dir: runs/experiments/prior_gain
  init_weights: src/monoprior/weights/mpf-lite-learned.safetensors
  seed: 4
  accelerator: cpu
  devices: 1
  precision: 32-true
  threads: 1
  val_every_steps: 250
  val_batches: 10
  checkpoint_every_steps: 25
  log_every_steps: 10
  progress_bar: false
