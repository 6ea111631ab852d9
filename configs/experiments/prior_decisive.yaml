# Issue "Generalise", item 2, hint run 4: the Fusion MLP gets a fifth cue, the per-pixel spread of the
# matching scores over the planes (model.fusion_decisiveness, zero-initialised), so that its residual
# can act where the views cannot decide (spread ~0) and leave decisive pixels alone. Run 3
# (prior_gain.yaml, four cues at 30x) followed a scaled prior where the views decide as much as where
# they cannot. Fine-tunes the shipped mpf-lite-learned with the same ambiguous / scene-scale / prior-failure
# tuples, the fusion modules at 10x (30x cost accuracy, 100x diverged). Measured by
# scripts/prior_sensitivity.py and scripts/estimators.py --experiments on the validation sets.
#   python -m monoprior train --config configs/experiments/prior_decisive.yaml --max-time 2400
model:
  preset: lite
  ablation: FMV
  sweep_hints: true
  fusion_decisiveness: true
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
  fusion_lr_mult: 10.0
  hint_lr_mult: 20.0
  max_steps: 400
  milestones: [0.7, 0.9]
trainer:
  out_dir: runs/experiments/prior_decisive
  init_weights: src/monoprior/weights/mpf-lite-learned.safetensors
  seed: 6
  accelerator: cpu
  devices: 1
  precision: 32-true
  threads: 1
  val_every_steps: 200
  val_batches: 10
  checkpoint_every_steps: 25
  log_every_steps: 10
  progress_bar: false
