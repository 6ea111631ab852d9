# The paper's recipe (docs/method.md §5.1): ScanNetV2, SimpleRecon's schedule, 2 GPUs x batch 16 (DDP).
#   monoprior train --config configs/train_paper_scannet.yaml \
#       --data.sequences '[/data/scannet/train_scans.txt]' --data.val_sequences '[/data/scannet/val_scans.txt]' \
#       --data.prior_weights /models/metric3d_vit_small.pth --data.prior_options '{repo: /src/Metric3D}'
# A data.sequences entry may be a sequence folder, a glob ("/data/scannet/scans/scene*_00") or a .txt
# file listing one folder per line (relative paths are relative to the list file). Tuples come from the
# DeepVideoMVS crawler (SimpleRecon's train/val tuple files are regenerated, docs/method.md §5.4).
model:
  preset: paper          # 512x384, 64 planes, 7 sources, EfficientNetV2-S, MLP 202-128-128-1
  ablation: FMV          # full MPF (Table 6: base, F, FM, FMV)
loss: {}                 # the paper's objective (monoprior.losses.LossConfig defaults)
data:
  sequences: []          # ScanNetV2 train split (1,201 scans): give them on the command line
  val_sequences: []      # ScanNetV2 val split (312 scans)
  format: scannet
  batch_size: 16         # per GPU (SimpleRecon: 16 per process on 2 GPUs)
  val_batch_size: 16
  num_workers: 8
  augment: true
  flip_prob: 0.5
  prior: metric3d        # frozen Metric3Dv2, cached on disk before training starts
  prior_weights: null
  prior_device: cuda
  prior_options: {}      # e.g. {repo: /path/to/Metric3D} (a local clone for torch.hub, offline)
optim:
  lr: 1.0e-4
  weight_decay: 1.0e-4
  max_steps: 110000      # decays x0.1 at 70k and x0.01 at 80k
  milestones: [0.636363636, 0.727272727]
  gamma: 0.1
  grad_clip_norm: 1.0
trainer:
  out_dir: runs/paper_scannet
  seed: 0
  accelerator: gpu
  devices: 2
  strategy: ddp
  precision: 16-mixed
  val_every_steps: 1000
  val_batches: 100
  checkpoint_every_steps: 1000
  log_every_steps: 50
  tensorboard: true
