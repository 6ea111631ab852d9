# Campaign stage 1 (scripts/campaign.py): the base model (SimpleRecon, no prior) at low resolution
# from the ImageNet encoders, the stage every Table 6 row starts from. 128x96 costs about a quarter
# of 256x192 per tuple; the network is fully convolutional, so every tensor carries over.
model:
  preset: lite
  ablation: base
  image_width: 128
  image_height: 96
loss:                      # SimpleRecon's objective (LossConfig.simplerecon()): its normals loss, no MPF Sobel
  normal_weight: 0.0       # normal loss; the virtual-plane term follows model.ablation (off for base)
  sr_normal_weight: 1.0
data:
  sequences: [data/train_sequences.txt]
  val_sequences: [data/val_sequences.txt]
  val_tuples_file: data/tuples_val.txt
  batch_size: 4
  val_batch_size: 4
  num_workers: 0
  prior: none
optim:
  lr: 2.0e-4
  max_steps: 3000
  milestones: []           # constant: the rows' own stages decay
trainer:
  out_dir: runs/campaign/shared
  seed: 0
  accelerator: cpu
  devices: 1
  precision: 32-true
  threads: 1
  encoder_weights: ../shared/models/tf2_mobilenet_v2_1.0_224_ptq.tflite
  val_every_steps: 500
  val_batches: 10
  checkpoint_every_steps: 50
  log_every_steps: 10
  progress_bar: false
