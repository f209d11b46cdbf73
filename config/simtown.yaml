# sim-town `standard` on this 2-core CPU: the paper's recipe scaled down (the CPU recipe).
#
#   biloc simulate --preset standard --out data/simtown-standard        # bags + splits.yaml (never committed)
#   biloc train --config config/simtown.yaml --data data/simtown-standard --out runs/sim_teacher   # the teacher
#   biloc train --config config/simtown.yaml --data data/simtown-standard --out runs/sim_bhvit \
#       --set train.stage=student --set model.preset=bhvit-t
#   biloc train --config config/simtown.yaml --data data/simtown-standard --out runs/sim_biloc \
#       --set train.stage=student --set model.preset=biloc-t --set aux.enabled=true --set train.teacher=runs/sim_teacher
#   biloc evaluate --model runs/sim_biloc --bags data/simtown-standard/test_00 data/simtown-standard/test_01 \
#       --out eval/sim_biloc
#
# --data DIR reads DIR/splits.yaml (the train and validation drives; without it, data.bags below, which resolve from
# this file's folder). Command-line paths resolve from the working directory.
#
# How and why it is scaled down (paper: batch 50, 200 epochs of ~100k-157k frames, ViT-S-sized models, one GPU):
# - models: the CPU-scale presets (`<name>-t`: every width x 1/8, every depth x 1/2, the same factors for all
#   presets so relative costs stay as in Table 1). The teacher's full-resolution ConvStem dominates its cost on a
#   CPU (diffloc-t: 1.2 windows/s against 3.1 windows/s with the patch stem, docs/BENCHMARKS.md), so the sim-town
#   teacher uses the patch stem (`model.preset_overrides` below: it applies to diffloc-t only, so a student
#   chosen with --set model.preset=... keeps its preset's own backbone).
# - data: sim-town standard holds ~2,400 training frames (4 drives, every 4th sweep: 0.4 s apart), 50-80x fewer
#   than Oxford/NCLT, so one epoch is ~150 steps of 16 windows instead of ~2,000 steps of 50.
# - batch 16 instead of 50: on a small data set a smaller batch gives more optimizer steps per epoch; the learning
#   rate (1e-3), AdamW, warm-up then cosine per iteration, clipping at 1.0 are the paper's.
# - epochs 20 instead of 200 (warm-up 1 instead of 5), so that a binary student (bhvit-t: ~15 windows/s fp32, one
#   thread, shared machine) runs ~20 x 2,000 / 15 s ~ 45 min plus validation, inside the ~90 min a session allows;
#   the auxiliary gradient stops at the same 40 % of training (epoch 8 of 20, the paper's 80 of 200).
#   The teacher at ~3 windows/s needs ~11 min per epoch: give it --set train.epochs=8 (or two sessions with
#   --resume) - the experiment script sizes this; every run resumes after a kill.
# - fp32: bf16 autocast is SLOWER on this CPU (no AVX-512 BF16 / AMX): 0.4-0.6x (docs/BENCHMARKS.md).
# - validation on the validation drive (another drive seed), never on the test drives.
# - the decoder must be made to use the frame feature (docs/training.md, "Making the decoder use the scan"): the
#   8-epoch pilot teacher of DiffLoc's plain recipe decoded the same poses from shuffled features as from the
#   right ones, and its features retrieved no better than chance. So: feature_standardisation (the decoder sees
#   per-channel standardised tokens), noise_samples: 8 (eight (t, noise) draws per window on one encoder pass: the
#   decoder costs little next to the encoder), and x0_clip: 3 (DDIM's x0 estimates clamped to 3 training stds,
#   so an undertrained decoder cannot send a pose kilometres off the map).
# - prediction: x0 (every run, teacher and students alike): the denoiser outputs the pose and training fits it with
#   DiffLoc's two L1 terms in pose space. On the repeated `small` drives it was the best teacher at 15 epochs
#   (67.6 m on val_00 against 80.7 m for DiffLoc's noise L1, both with the pose head; docs/training.md).
name: simtown
data:
  bags: [../data/simtown-standard/train_00, ../data/simtown-standard/train_01,
         ../data/simtown-standard/train_02, ../data/simtown-standard/train_03]
  val_bags: [../data/simtown-standard/val_00]
  cloud_topic: /velodyne_points
  pose_topic: /ground_truth
  sensor: hdl32e                     # sim-town ray-casts an HDL-32E: ring rows
  pose_frame: base_link
model:
  preset: diffloc-t
  preset_overrides:
    diffloc-t: {backbone: {kwargs: {stem: patch}}}
  ddim_steps: 10
  hypotheses: 1
  x0_clip: 3.0                       # DDIM x0 clamp (3 training stds; rotations kept valid): see below
  prediction: x0                     # the denoiser outputs the pose, not DiffLoc's noise: see below
train:
  stage: teacher
  epochs: 20
  warmup_epochs: 1
  batch_size: 16
  lr: 0.001
  weight_decay: 0.01
  binary_weight_decay: 0.0
  grad_clip: 1.0
  noise_samples: 8                   # (t, noise) draws per window per encoder pass: see below
  feature_standardisation: true
  bf16: false
  seed: 0
  val_every: 1
aux:
  lambda1: 0.8
  lambda2: 0.05
  stop_fraction: 0.4
augment:
  enabled: false                     # see docs/objectives.md: copies are made at cache build when enabled
  copies: 1
  label_mode: consistent
eval:
  hypotheses: 1
  batch_size: 32
