"""Cost-volume figures: matching distributions (Fig. 3) and confidence maps (Fig. 5)."""

from __future__ import annotations


import cv2
import numpy as np
import pytest
import torch

from depthformer.data.batch import collate_frames
from depthformer.data.sequence import FrameSequence, SequenceDataset
from depthformer.data.synthetic import SyntheticSceneSpec, generate_sequence
from depthformer.models.factory import build_model
from depthformer.testing import tiny_config
from depthformer.viz.cost_volume import (
    colorize_confidence,
    matching_curves,
    ssim_volume,
    write_confidence_map,
    write_cost_volume_figures,
)
from depthformer.viz.cost_volume import _matching_source

PIXELS = [(10, 50), (100, 40), (180, 20)]


@pytest.fixture(scope="module")
def model_and_batch():
    torch.manual_seed(0)
    cfg = tiny_config()  # 192×64 input, 16 bins; untrained weights suffice here
    model = build_model(cfg.model).eval()
    seq = generate_sequence(11, SyntheticSceneSpec(height=64, width=192, num_frames=3, num_boxes=2))
    dataset = SequenceDataset([FrameSequence(seq.images, seq.K, seq.depths, seq.T_world_cam)], 64, 192, (-1,))
    return model, collate_frames([dataset[0], dataset[1]])


def test_ssim_volume_agrees_with_the_plane_sweep_baseline(model_and_batch):
    model, batch = model_and_batch
    with torch.no_grad():
        output = model(batch, compute_baselines=True)
        features, source = _matching_source(model, batch, output)
        similarity, valid = ssim_volume(features, source)
    assert similarity.shape == valid.shape == output.cost_volume.attention.shape
    best = similarity.masked_fill(~valid, -float("inf")).argmax(1)
    best = torch.where(valid.any(1), best, similarity.shape[1] - 1)  # the baseline's rule without valid bins
    depth = output.depth_bins.gather(1, best.flatten(1)).reshape(best.shape)
    torch.testing.assert_close(depth[:, None], output.ssim_depth)


def test_matching_curves_are_distributions(model_and_batch):
    model, batch = model_and_batch
    with torch.no_grad():
        output = model(batch)
        curves = matching_curves(model, batch, PIXELS, index=1, output=output)
    D = output.depth_bins.shape[1]
    assert curves.attention.shape == curves.ssim.shape == (3, D) and curves.depth_bins.shape == (D,)
    assert curves.grid_pixels == ((2, 12), (25, 10), (45, 5))  # input 192×64 → matching grid 48×16
    u, v = curves.grid_pixels[1]
    np.testing.assert_allclose(curves.attention[1], output.cost_volume.attention[1, :, v, u].numpy(), rtol=1e-6)
    for row in (*curves.attention, *curves.ssim):
        assert row.min() >= 0 and row.sum() == pytest.approx(1.0, abs=1e-4)
    assert (curves.gt_depth > 0).all()  # synthetic scenes have exact depth everywhere
    with pytest.raises(ValueError, match="outside"):
        matching_curves(model, batch, [(192, 0)], output=output)


def test_figures_are_written(model_and_batch, tmp_path):
    model, batch = model_and_batch
    curves_png, confidence_png = write_cost_volume_figures(model, batch, PIXELS, tmp_path)
    curves = cv2.imread(str(curves_png))
    assert curves.shape == (round(64 * 640 / 192) + 3 * 220, 640, 3)  # the image on top, a 220-pixel plot per pixel
    confidence = cv2.imread(str(confidence_png))
    assert confidence.shape == (2 * 64 + 12 + 16, 192, 3)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["confidence.png", "matching_curves.png"]


def test_confidence_colours(tmp_path):
    rgb = colorize_confidence(np.array([[0.0, 1.0, np.nan, 2.0]]))
    assert rgb.dtype == np.uint8 and rgb.shape == (1, 4, 3)
    assert rgb[0, 0].sum() < rgb[0, 1].sum()  # viridis: dark purple → bright yellow
    np.testing.assert_array_equal(rgb[0, 2], rgb[0, 0])  # NaN drawn as 0
    np.testing.assert_array_equal(rgb[0, 3], rgb[0, 1])  # clipped to 1
    path = write_confidence_map(np.random.default_rng(0).random((4, 8)), tmp_path / "c.png")
    assert cv2.imread(str(path)).shape == (4 + 12 + 16, 8, 3)
