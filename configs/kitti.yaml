# The paper's KITTI setting: the default model, loss and schedule. It also takes what a
# config cannot hold, and `depthformer train` warns when a run lacks it:
# - ImageNet-pretrained ResNets: `--pretrained PATH` (a torchvision-format ResNet state_dict;
#   nothing is downloaded). From scratch the results are not the paper's.
# - An effective batch of 8: `torchrun --nproc_per_node 8 -m depthformer train ...` at the default
#   train.batch_size=1, or on one GPU `--set train.batch_size=8` at the same learning rate 2e-4
#   (DDP averages the 8 gradients, so both take the same step).
# Two defaults are ours, not the paper's: loss.volume_photometric=1, the cost volume's photometric
# loss, without which the matcher's gradient sits below Adam's eps and it does not learn
# (depthformer/losses/volume.py; --set loss.volume_photometric=0 is the paper's literal objective); and
# train.coarse_steps=100, the first steps at 192x64, without which the pose network rarely finds
# the motion from scratch at 640x192 (--set train.coarse_steps=0 is the paper's).
# Point data.root at a KITTI raw folder.
data:
  dataset: kitti
  split: eigen_zhou
