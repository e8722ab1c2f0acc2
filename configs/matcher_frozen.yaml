# Transfer, step 2 (paper §4.5): self-supervised training with the pre-trained matcher frozen.
#   depthformer train --config configs/matcher_frozen.yaml --run-dir runs/matcher_frozen
# Reads the matcher of configs/matcher_pretrain.yaml's run (train.matcher_init; another path with
# --set train.matcher_init=CKPT) and keeps it fixed (train.freeze_matcher). Then the photometric
# objective with the pose network's own motion, ManyDepth's ratio test (loss.use_teacher_mask,
# on by default) and depth hints from the volume's D̂_C (loss.volume_hints, ours,
# losses/hints.py). Over four seeds the decoded depth beat its single-frame teacher by 13.7 % in
# mean AbsRel (benchmarks/results/pose_split_640x192_h100/ratio_test_hints_4_seeds.json); a run
# without the hints trailed it (+6 %), a shorter one without the ratio test by far (+65 %:
# ratio_test_controls.json there).
# Evaluate with: python -m benchmarks.tools.true_pose_eval runs/matcher_frozen/checkpoints/last.pt
#   --by-parallax --split-motion
# Budget: the measured runs were capped at 4.5-5 minutes, two or three side by side on one H100,
# and ended at 915-998 steps; 1000 here.
data:
  dataset: synthetic
  height: 192
  width: 640
  num_workers: 3
  synthetic:
    train_seeds: [0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15]
    val_seeds: [1000]
    frames_per_sequence: 48
model:
  matching_channels: 64
  attention_heads: 4
  num_bins: 64
  self_attention: target
  # The pose network's scale is its own: the ManyDepth range follows it where fixed metric bins
  # would not.
  adaptive_bins: true
  volume_mask: valid
train:
  # Measured at 640x192 from the first step; the coarse start (train.coarse_steps) is not
  # measured with a pre-trained matcher.
  coarse_steps: 0
  matcher_init: runs/matcher_pretrain/checkpoints/last.pt
  freeze_matcher: true
  batch_size: 2
  max_steps: 1000
  lr_step_epochs: 1000
  freeze_last_epochs: 0
  checkpoint_every: 1000000
  log_every: 25
loss:
  use_teacher_mask: true
  volume_hints: 1.0
  automask_warmup_steps: 50
  teacher_mask_confident_only: true
  # The cost volume's photometric loss trains the matcher only, which is frozen here: off, as in
  # the measured runs (it would cost time and change nothing).
  volume_photometric: 0.0
