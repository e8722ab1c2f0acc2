# The default architecture trained on procedural synthetic sequences (GPU-sized).
data:
  dataset: synthetic
  num_workers: 4
  synthetic:
    train_seeds: [0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15]
    frames_per_sequence: 48
train:
  batch_size: 4
  max_steps: 5000
loss:
  automask_warmup_steps: 50  # from scratch: see LossConfig.automask_warmup_steps
