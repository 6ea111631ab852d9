# Issue "Generalise", the far range: the shipped mpf-lite-learned continued with its planes (and the
# sigmoid output's range) widened from 0.25-5 m to 0.25-10 m (SimpleRecon's evaluation range), the same
# 32 planes (12.6 % apart in depth instead of 10 %), on the shipped training tuples plus six procedural
# halls 9-14 m across (data/synth_far_train, scenes 4000-4005 of seed 0: configs/data_split.json
# synthetic.far_train_*; the validation halls are scenes 3000-3001), with the shipped last stage's
# scene-scale augmentation. The plane sweep (hints, hybrid) keeps its 0.25-5 m planes. Not shipped;
# measured by scripts/estimators.py --experiments (rows far-planes-*) on the validation sets.
#   python -m monoprior train --config configs/experiments/far_planes.yaml --max-time 4800
model:
  preset: lite
  ablation: FMV
  sweep_hints: true
  max_depth: 10.0
loss: {}
data:
  sequences: [data/train_sequences_far.txt]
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
  max_steps: 700
  milestones: [0.7, 0.9]
trainer:
  out_dir: runs/experiments/far_planes
  init_weights: src/monoprior/weights/mpf-lite-learned.safetensors
  seed: 11
  accelerator: cpu
  devices: 1
  precision: 32-true
  threads: 1
  val_every_steps: 350
  val_batches: 10
  checkpoint_every_steps: 25
  log_every_steps: 10
  progress_bar: false
