# The default architecture trained on procedural synthetic sequences (GPU-sized).
data:
  dataset: synthetic
  num_workers: 4
  synthetic:
    train_seeds: [0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15]
    frames_per_sequence: 48
model:
  # From scratch the self-supervised scale is arbitrary (about 1/300 of the truth on the tiny CPU
  # runs, benchmarks/results/tiny_cpu_volume_mask_fast.json), so fixed 0.1-100 m bins leave the
  # scene to the first few; ManyDepth's range (EMA of the teacher's min/max) follows the scale.
  adaptive_bins: true
  # From scratch, the released code's decoder mask (all candidates valid) rather than the paper's
  # λ_min one: with it the decoder's loss reaches the matcher, and in the 2200-step tiny CPU pair
  # every output learnt (decoded 0.44, D_C 0.47, SAD arg-min 1.21) where the λ_min mask left
  # them at 0.60 / 2.48 / 1.76 (benchmarks/results/tiny_cpu_long_adaptive_*.json).
  volume_mask: valid
train:
  batch_size: 4
  max_steps: 5000
loss:
  automask_warmup_steps: 50  # from scratch: see LossConfig.automask_warmup_steps
  # From scratch, ManyDepth's ratio test only where the matcher is confident (c >= lambda_min).
  # With the plain test 2 of 3 tiny 2200-step runs failed (decoded AbsRel 1.26, 1.29; 54-69 % of
  # their pixels sent to the teacher); with the confident-only test none failed and the cost
  # volume learnt (D_C 0.46-0.81; benchmarks/results/tiny_cpu_long_seed*_*teacher_mask.json).
  teacher_mask_confident_only: true
