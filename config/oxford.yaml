# Oxford Radar RobotCar with the paper's settings (BiLoc Sec. 4.1; DiffLoc's framework).
# Bags: `biloc convert oxford ...` (docs/datasets.md); relative paths are resolved from this file's directory,
# `--bags` replaces data.bags. Teacher: `biloc train --config config/oxford.yaml --out runs/ox_teacher`;
# BiLoc student: add --set train.stage=student --set model.preset=biloc --set aux.enabled=true
#                    --set train.teacher=runs/ox_teacher
# No DINOv2 weights can be downloaded here: the teacher trains from scratch unless its backbone is initialised from
# a local weights file (biloc_core.models.teacher.load_dinov2_weights); results must say which.
name: oxford
data:
  bags: [../data/oxford/2019-01-11-14-02-26, ../data/oxford/2019-01-14-12-05-52,
         ../data/oxford/2019-01-14-14-48-55, ../data/oxford/2019-01-18-15-20-12]
  val_bags: []                       # the paper has no validation split; never put a test sequence here
  sensor: hdl32e                     # ring rows from the HDL-32E's elevations (+10.67 .. -30.67 deg)
  projection:                        # DiffLoc's Oxford statistics re-expressed in our frames (docs/datasets.md)
    mean: [5.05, 0.77, 0.14, -0.60, 8.43]
    std: [7.94, 7.74, 5.12, 1.04, 13.72]
  pose_frame: base_link
model:
  preset: diffloc                    # teacher; students: reactnet | binaryvit | bhvit | biloc
  ddim_steps: 10                     # paper: 10 DDIM steps on Oxford
  hypotheses: 1
train:
  stage: teacher
  epochs: 200
  warmup_epochs: 5
  batch_size: 50
  lr: 0.001
  weight_decay: 0.01
  binary_weight_decay: 0.0
  grad_clip: 1.0
  bf16: false                        # on a GPU/AMX machine set true
  device: auto                       # the GPU when present (torchrun: the LOCAL_RANK GPU)
  seed: 0
  val_every: 0
aux:
  lambda1: 0.8
  lambda2: 0.05
  stop_fraction: 0.4                 # the auxiliary gradient to the backbone stops after epoch 80 of 200
augment:
  enabled: false                     # BiLoc does not state augmentation; see docs/objectives.md for how it works
eval:
  hypotheses: 1
