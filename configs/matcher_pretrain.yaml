# Transfer, step 1 (paper §4.5): pre-train the matching module alone where depth is known.
#   depthformer train --config configs/matcher_pretrain.yaml --run-dir runs/matcher_pretrain
# The matcher (features, epipolar transformer, context adjustment) is trained with the scenes'
# true camera motion, regressing D̂_H and D̂_C onto the true depth (losses/supervised.py), plus the
# cost volume's cross-entropy at the true depth (loss.matching_volume; without it D̂_H stayed at
# AbsRel 0.943, with it 0.238: benchmarks/results/matcher_pretraining_640x192_h200.json).
# Needs true depth and poses (synthetic here; DDAD also has them); one process. The model is
# that of configs/synthetic_benchmark.yaml with the released code's target self-attention; the
# attention backend is left to DEPTHFORMER_BACKEND / auto (triton on a GPU).
# Budget: the measured matchers had 1 minute alone on an H100, 425-525 steps; 500 here.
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
  adaptive_bins: true
  volume_mask: valid
train:
  # Measured at 640x192 from the first step; the coarse start (train.coarse_steps) is not
  # measured with a pre-trained matcher.
  coarse_steps: 0
  objective: matching_supervised
  batch_size: 2
  max_steps: 500
  lr_step_epochs: 1000
  freeze_last_epochs: 0
  checkpoint_every: 1000000
  log_every: 25
loss:
  matching_volume: 1.0
  automask_warmup_steps: 50
  teacher_mask_confident_only: true
