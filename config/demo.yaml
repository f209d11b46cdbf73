# sim-town `demo`: the shipped default model (issue 21; docs/demo-model.md has every command and its wall time).
# scripts/train_demo_model.sh runs these steps (resumable):
#
#   biloc simulate --preset demo --out data/demo                                   # bags + splits.yaml
#   biloc train --config config/demo.yaml --out runs/demo_teacher --threads 1       # bhvit-fp-t, the teacher
#   biloc train --config config/demo.yaml --out runs/demo_biloc --threads 1 \
#       --set train.stage=student --set model.preset=biloc-t --set model.overrides={} \
#       --set aux.enabled=true --set train.teacher=$PWD/runs/demo_teacher --set train.epochs=16   # the BiLoc student
#   biloc export --checkpoint runs/demo_biloc --out biloc_core/default_model/biloc-t-demo.deploy.safetensors
#
# One torch thread: two spun on the shared 2 cores (~30x slower). The student trains 16 epochs (the standard
# comparison's student length; the hour's budget), the teacher the 20 below.
# The recipe is config/simtown.yaml's (the CPU recipe: x0 prediction, eight noise draws per window, standardised
# features, the DDIM x0 clamp) with the comparison's teacher, BHViT's full-precision twin trained with the
# students' losses (biloc_core.experiment.FP_TEACHER), batch 8 (the standard profile's), and the demo's bags: its
# seven training drives and its validation drive. The held-out drives (demo, test_00, test_01) are never named here.
# Paths are relative to this file. The teacher and the student share one frame cache (runs/demo_cache).
name: demo
data:
  bags: [../data/demo/train_00, ../data/demo/train_01, ../data/demo/train_02, ../data/demo/train_03,
         ../data/demo/train_04, ../data/demo/train_05, ../data/demo/train_06]
  val_bags: [../data/demo/val_00]
  cloud_topic: /velodyne_points
  pose_topic: /ground_truth
  sensor: hdl32e
  pose_frame: base_link
  cache_dir: ../runs/demo_cache
model:
  preset: bhvit-fp-t
  overrides: {}
  ddim_steps: 10
  hypotheses: 1
  x0_clip: 3.0
  prediction: x0
train:
  stage: teacher
  epochs: 20
  warmup_epochs: 1
  batch_size: 8
  lr: 0.001
  weight_decay: 0.01
  binary_weight_decay: 0.0
  grad_clip: 1.0
  noise_samples: 8
  feature_standardisation: true
  bf16: false
  seed: 0
  val_every: 1
aux:
  lambda1: 0.8
  lambda2: 0.05
  stop_fraction: 0.4
augment:
  enabled: false
  copies: 1
  label_mode: consistent
eval:
  hypotheses: 1
  batch_size: 32
