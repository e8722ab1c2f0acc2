# A model small enough for CPU tests, the demo and smoke training (differences from the paper's
# KITTI defaults only).
data:
  dataset: synthetic
  height: 64
  width: 192
  num_workers: 0
model:
  matching_channels: 16
  attention_heads: 2
  attention_layers: 2
  num_bins: 16
  context_blocks: 2
train:
  batch_size: 2
  max_steps: 300
  checkpoint_every: 100
  log_every: 10
  lr_step_epochs: 1000
loss:
  automask_warmup_steps: 50  # from scratch: see LossConfig.automask_warmup_steps
