"""Datasets: KITTI raw, DDAD, folders of frames or videos, synthetic scenes."""
