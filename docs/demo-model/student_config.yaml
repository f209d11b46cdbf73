name: demo
root: /work/wt-demo/config
data:
  bags:
  - ../data/demo/train_00
  - ../data/demo/train_01
  - ../data/demo/train_02
  - ../data/demo/train_03
  - ../data/demo/train_04
  - ../data/demo/train_05
  - ../data/demo/train_06
  val_bags:
  - ../data/demo/val_00
  cache_dir: ../runs/demo_cache
  cloud_topic: /velodyne_points
  pose_topic: /ground_truth
  sensor: hdl32e
  projection: {}
  pose_frame: base_link
model:
  preset: biloc-t
  overrides: {}
  ddim_steps: 10
  hypotheses: 1
  x0_clip: 3.0
  prediction: x0
train:
  stage: student
  epochs: 16
  warmup_epochs: 1.0
  batch_size: 8
  lr: 0.001
  weight_decay: 0.01
  binary_weight_decay: 0.0
  betas:
  - 0.9
  - 0.999
  min_lr_ratio: 0.0
  grad_clip: 1.0
  noise_scale: 0.0
  noise_samples: 8
  loss_weighting: uniform
  feature_standardisation: true
  feature_stat_frames: 256
  pose_head_weight: 0.0
  bf16: false
  seed: 0
  teacher: /work/wt-demo/runs/demo_teacher
  device: cpu
  max_steps_per_epoch: 0
  log_every: 1
  val_every: 1
aux:
  enabled: true
  lambda1: 0.8
  lambda2: 0.05
  stop_fraction: 0.4
  mask_form: residual
  sinkhorn_eps: 0.1
  sinkhorn_iters: 50
  pose_scale_m: 10.0
  pose_scale_deg: 30.0
  unrolled: true
augment:
  enabled: false
  copies: 1
  label_mode: consistent
  p_translate: 0.5
  translate_m:
  - - -5.0
    - 5.0
  - - -3.0
    - 3.0
  - - -1.0
    - 0.0
  p_rotate: 0.5
  roll_deg: 5.0
  pitch_deg: 5.0
  yaw_deg: 45.0
eval:
  hypotheses: 1
  seen_radius_m: 5.0
  seen_heading_deg: 30.0
  pose_frame: base_link
  batch_size: 32
