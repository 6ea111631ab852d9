# Issue "Generalise", the far range on real images: the shipped far-range network (mpf-lite-far, run 6)
# continued 700 steps with most tuples' whole scene scaled 1-2.5x (translations, GT and prior depth
# together; images as they are), so that the real training rooms (TUM fr1_xyz, ICL-NUIM kt2 heads, the
# procedural rooms, Replica) also come at 2.5-10 m and the far range is not learned from the six
# procedural halls alone. Measured as the default's far network by scripts/estimators.py --experiments
# (row far-real-default, the default's own adaptation) on the validation sets only.
#   python -m monoprior train --config configs/experiments/far_planes_real.yaml --max-time 2400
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
  scene_scale: {prob: 0.7, scale_range: [1.0, 2.5]}
optim:
  lr: 5.0e-5
  max_steps: 700
  milestones: [0.7, 0.9]
trainer:
  out_dir: runs/experiments/far_planes_real
  init_weights: src/monoprior/weights/mpf-lite-far.safetensors
  seed: 13
  accelerator: cpu
  devices: 1
  precision: 32-true
  threads: 1
  val_every_steps: 700
  val_batches: 10
  checkpoint_every_steps: 25
  log_every_steps: 10
  progress_bar: false
