# The paper's KITTI setting: all defaults. Point data.root at a KITTI raw folder.
data:
  dataset: kitti
  split: eigen_zhou
