# NCLT with the paper's settings (BiLoc Sec. 4.1; DiffLoc's framework).
# Bags: `biloc convert nclt ...` (docs/datasets.md); relative paths are resolved from this file's directory,
# `--bags` replaces data.bags. Teacher: `biloc train --config config/nclt.yaml --out runs/nclt_teacher`;
# BiLoc student: add --set train.stage=student --set model.preset=biloc --set aux.enabled=true
#                    --set train.teacher=runs/nclt_teacher
# No DINOv2 weights can be downloaded here: the teacher trains from scratch unless its backbone is initialised from
# a local weights file (biloc_core.models.teacher.load_dinov2_weights); results must say which.
name: nclt
data:
  bags: [../data/nclt/2012-01-22, ../data/nclt/2012-02-02, ../data/nclt/2012-02-18, ../data/nclt/2012-05-11]
  val_bags: []                       # the paper has no validation split; never put a test date here
  sensor: hdl32e
  projection:                        # DiffLoc's NCLT statistics re-expressed in our frames (docs/datasets.md)
    mean: [7.60, -0.02, 0.55, 1.33, 11.24]
    std: [5.38, 6.43, 6.22, 1.49, 23.35]
  pose_frame: base_link
model:
  preset: diffloc
  ddim_steps: 15                     # paper: 15 DDIM steps on NCLT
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
  bf16: false
  device: auto
  seed: 0
  val_every: 0
aux:
  lambda1: 0.8
  lambda2: 0.05
  stop_fraction: 0.4
augment:
  enabled: false
eval:
  hypotheses: 1
