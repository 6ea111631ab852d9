# Issue "Generalise", item 2: the prior anchor (model.prior_anchor, src/monoprior/model/anchor.py). The
# shipped mpf-lite-learned, frozen, with the anchor on top: a frame whose raw matching scores hardly vary
# over the planes (the views cannot decide) takes the prior's scale. Only the anchor's six numbers train
# (optim.train_only), from a threshold on the scores' spread that the measured spreads suggest (0.16:
# ambiguous tuples 0.03-0.125, decisive median 0.32-0.41 on the TUM / ICL validation tails), on the
# ambiguous tuples (the prior the only metric cue), the scene-scale and the prior-failure tuples (the
# prior wrong where the views decide). Runs 3 and 4 (prior_gain.yaml, prior_decisive.yaml) trained the
# whole network on the same tuples and taught it to lean on the prior everywhere; here the network
# cannot change. Measured by scripts/prior_sensitivity.py and scripts/estimators.py --experiments.
#   python -m monoprior train --config configs/experiments/prior_anchor.yaml --max-time 2400
model:
  preset: lite
  ablation: FMV
  sweep_hints: true
  prior_anchor: true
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
  ambiguous_tuples: {prob: 0.25, scale_range: [0.8, 1.25]}
optim:
  lr: 1.0e-2
  weight_decay: 0.0
  train_only: [prior_anchor.]
  max_steps: 300
  milestones: [0.7, 0.9]
trainer:
  out_dir: runs/experiments/prior_anchor
  init_weights: src/monoprior/weights/mpf-lite-learned.safetensors
  seed: 7
  accelerator: cpu
  devices: 1
  precision: 32-true
  threads: 1
  val_every_steps: 150
  val_batches: 10
  checkpoint_every_steps: 25
  log_every_steps: 10
  progress_bar: false
