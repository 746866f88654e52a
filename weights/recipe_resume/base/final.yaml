aux:
  bev_semantic: false
backbone:
  bev_channels: 64
  bev_fpn: false
  fusion_block_exp: 4
  fusion_heads: 4
  fusion_layers: 1
  image_encoder:
    depths:
    - 1
    - 1
    - 2
    - 1
    group_width: 8
    se_ratio: 0.25
    stem_width: 16
    widths:
    - 24
    - 48
    - 96
    - 192
  image_size:
  - 128
  - 512
  img_anchors:
  - 4
  - 16
  lidar_anchors:
  - 8
  - 8
  lidar_encoder:
    depths:
    - 1
    - 1
    - 2
    - 1
    group_width: 8
    se_ratio: 0.25
    stem_width: 16
    widths:
    - 24
    - 48
    - 96
    - 192
  lidar_size:
  - 256
  - 256
  normalize_imagenet: true
denoiser:
  d_model: 96
  ff_mult: 2
  n_heads: 4
  n_layers: 2
  n_waypoints: 8
  speed_scale: 0.1
  tp_scale: 0.03125
diffusion:
  clip_sample: true
  ddim_steps: 2
  eta: 0.0
  num_candidates: 128
  train_steps: 100
  x_range:
  - -4.0
  - 28.0
  y_range:
  - -16.0
  - 16.0
name: lite
runtime:
  bf16_on_cpu: false
  cudnn_benchmark: false
  half_on_cuda: false
  parallel_on_cpu: false
