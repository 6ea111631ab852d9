# A run sized for this machine (2 CPU cores, no GPU): the lite model on synthetic rooms with the
# FastDepth prior. Long runs are meant to be staged with --max-time and --resume:
#   monoprior train --config configs/train_lite_cpu.yaml --max-time 01:00:00
#   monoprior train --resume runs/lite_cpu/checkpoints/last.ckpt --max-time 01:00:00
model:
  preset: lite           # 256x192, 32 planes, MobileNetV2 encoder
  ablation: FMV
loss: {}
data:
  synthetic_scenes: 8    # generated once into synthetic_dir (monoprior.synthetic, dvmvs layout)
  synthetic_frames: 300
  synthetic_size: [256, 192]
  synthetic_dir: data/synthetic_train
  sequences: []          # add real sequences (any supported layout) here
  val_fraction: 0.05
  batch_size: 2
  val_batch_size: 2
  num_workers: 1         # one loader process with one thread beside the training thread
  prior: fastdepth
  prior_weights: ../shared/models/fast_depth_224.tflite
  prior_device: cpu
optim:
  lr: 1.0e-4
  max_steps: 20000       # SimpleRecon's schedule shape scaled to 20k steps
  milestones: [0.636363636, 0.727272727]
trainer:
  out_dir: runs/lite_cpu
  accelerator: cpu
  devices: 1
  precision: 32-true
  threads: 1
  val_every_steps: 500
  val_batches: 10
  checkpoint_every_steps: 100
  log_every_steps: 10
