# sim-town `tiny`: the quick start (README "Training and evaluation"), minutes on one CPU core.
#
#   biloc simulate --preset tiny --out data/tiny
#   biloc train --config config/tiny.yaml --data data/tiny --out runs/tiny_teacher
#   biloc train --config config/tiny.yaml --data data/tiny --out runs/tiny_biloc --set train.stage=student \
#       --set model.preset=biloc-t --set aux.enabled=true --set train.teacher=runs/tiny_teacher
#   biloc evaluate --model runs/tiny_biloc --bags data/tiny/test_00 --out eval/tiny_biloc
#   biloc export --checkpoint runs/tiny_biloc --out models/tiny_biloc.deploy.safetensors
#
# It shows the pipeline working end to end, not accuracy: one ~100 m training drive (34 scans), range images of
# 32 x 256 (half the paper's width), 4 epochs. The recipe of config/simtown.yaml with these changes; see
# there for the choices. `--data DIR` reads DIR/splits.yaml (train and validation bags) and replaces data.bags /
# data.val_bags below; paths on the command line resolve from the working directory, paths in this file from its
# folder.
name: tiny
data:
  bags: [../data/tiny/train_00]
  val_bags: [../data/tiny/val_00]
  cloud_topic: /velodyne_points
  pose_topic: /ground_truth
  sensor: hdl32e
  projection:
    width: 256
  pose_frame: base_link
model:
  preset: diffloc-t
  overrides:                         # every preset (teacher and students)
    image_hw: [32, 256]
  preset_overrides:                  # only while model.preset is this one: students do not inherit it
    diffloc-t: {backbone: {kwargs: {stem: patch}}}
  ddim_steps: 5
  hypotheses: 1
  x0_clip: 3.0
  prediction: x0
train:
  stage: teacher
  epochs: 4
  warmup_epochs: 1
  batch_size: 8
  lr: 0.001
  noise_samples: 4
  feature_standardisation: true
  feature_stat_frames: 32
  seed: 0
  val_every: 2
aux:
  stop_fraction: 0.5                 # the auxiliary gradient reaches the backbone in epochs 0-1
eval:
  hypotheses: 1
  batch_size: 16
