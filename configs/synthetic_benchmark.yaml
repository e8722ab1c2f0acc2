# Does it learn? On synthetic scenes (python -m benchmarks.synthetic_depth): the default
# architecture at reduced size, for a few minutes of a GPU shared by about five runs. The
# paper's resolution (640x192, a 48x160 matching grid: at 320x96 the true median parallax on the
# grid is only 1.1 px, benchmarks/results/synthetic_parallax.json), D = 64 bins, C = 64
# matching channels in 4 heads of 16 (the paper's head width), all 6 layers; the reference
# attention backend; a constant learning rate (the run is far shorter than the paper's schedule).
data:
  dataset: synthetic
  height: 192
  width: 640
  num_workers: 2
  synthetic:
    train_seeds: [0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15]
    val_seeds: [1000, 1001, 1002, 1003]
    frames_per_sequence: 48
model:
  matching_channels: 64
  attention_heads: 4
  num_bins: 64
  attention_backend: torch
  # From scratch the self-supervised scale is arbitrary: on the tiny CPU run the teacher's depth
  # sat at 0.13-1.2 m (true median 15.9 m), so only 5 of 16 fixed 0.1-100 m bins fell inside the
  # scene. The ManyDepth range (EMA of the teacher's min/max) follows the network's scale.
  adaptive_bins: true
  # From scratch, the released code's decoder mask (all candidates valid) rather than the paper's
  # λ_min one: with it the decoder's loss reaches the matcher, and in the 2200-step tiny CPU pair
  # every output learnt (decoded 0.44, D_C 0.47, SAD arg-min 1.21) where the λ_min mask left
  # them at 0.60 / 2.48 / 1.76 (benchmarks/results/tiny_cpu_long_adaptive_*.json).
  volume_mask: valid
train:
  batch_size: 2
  lr_step_epochs: 1000
  freeze_last_epochs: 0
  checkpoint_every: 1000000
  log_every: 25
loss:
  automask_warmup_steps: 50  # from scratch: see LossConfig.automask_warmup_steps
  # From scratch, ManyDepth's ratio test only where the matcher is confident (c >= lambda_min).
  # With the plain test 2 of 3 tiny 2200-step runs failed (decoded AbsRel 1.26, 1.29; 54-69 % of
  # their pixels sent to the teacher); with the confident-only test none failed and the cost
  # volume learnt (D_C 0.46-0.81; benchmarks/results/tiny_cpu_long_seed*_*teacher_mask.json).
  teacher_mask_confident_only: true
