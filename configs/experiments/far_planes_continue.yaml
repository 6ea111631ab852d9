# Issue "Generalise", the far range, second chunk: far_planes.yaml's weights (700 steps) continued 1400
# steps on the same data and options, from the same learning rate, decayed within the chunk.
#   python -m monoprior train --config configs/experiments/far_planes_continue.yaml --max-time 3900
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
  max_steps: 1400
  milestones: [0.7, 0.9]
trainer:
  out_dir: runs/experiments/far_planes_continue
  init_weights: runs/experiments/far_planes/weights.safetensors
  seed: 12
  accelerator: cpu
  devices: 1
  precision: 32-true
  threads: 1
  val_every_steps: 700
  val_batches: 10
  checkpoint_every_steps: 25
  log_every_steps: 10
  progress_bar: false
