name: lite
backbone:
  image_encoder:
    stem_width: 16
    widths:
    - 24
    - 48
    - 96
    - 192
    depths:
    - 1
    - 1
    - 2
    - 1
    group_width: 8
    se_ratio: 0.25
  lidar_encoder:
    stem_width: 16
    widths:
    - 24
    - 48
    - 96
    - 192
    depths:
    - 1
    - 1
    - 2
    - 1
    group_width: 8
    se_ratio: 0.25
  image_size:
  - 128
  - 512
  lidar_size:
  - 256
  - 256
  img_anchors:
  - 4
  - 16
  lidar_anchors:
  - 8
  - 8
  fusion_layers: 1
  fusion_heads: 4
  fusion_block_exp: 4
  normalize_imagenet: true
  bev_fpn: false
  bev_channels: 64
denoiser:
  d_model: 96
  n_layers: 2
  n_heads: 4
  ff_mult: 2
  n_waypoints: 8
  tp_scale: 0.03125
  speed_scale: 0.1
diffusion:
  train_steps: 100
  ddim_steps: 2
  eta: 0.0
  num_candidates: 128
  clip_sample: true
  x_range:
  - -4.0
  - 28.0
  y_range:
  - -16.0
  - 16.0
aux:
  bev_semantic: false
runtime:
  half_on_cuda: false
  cudnn_benchmark: false
  bf16_on_cpu: false
