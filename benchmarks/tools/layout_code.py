"""Control for the multi-frame depth: the same training with a learnt layout in place of its volume.

The multi-frame depth network receives, instead of the frame pair's masked cost volume, a
learnt per-pixel distribution over the D bins (``softmax`` of a ``(1, D, h, w)`` parameter,
uniform at the start), the same for every frame and batch. Everything else trains as in
``benchmarks.synthetic_depth``, the matcher and its losses included. A decoded depth that scores
as well as the run with its real volume gains nothing from what the volume says about each
frame: only a layout, which any learnt constant supplies.

    python -m benchmarks.tools.layout_code --grid 16x48 SYNTHETIC_DEPTH_ARGS...

``--grid`` is the matching grid, h×w = H/4 × W/4 of the training frames (16x48 for the tiny
config's 64×192, 48x160 at 640×192); frames of another size (the coarse start's) see the layout
resized to their grid. The record is ``synthetic_depth``'s; its ``volume_use`` probe then finds the
decoder indifferent to every edit of the (unused) volume.
"""

from __future__ import annotations

import argparse
from collections.abc import Iterator
from contextlib import contextmanager

import torch
import torch.nn.functional as F
from torch import nn

from depthformer.models.depth_net import DepthNet


@contextmanager
def layout_in_place_of_volume(grid: tuple[int, int]) -> Iterator[None]:
    """While active, every multi-frame :class:`DepthNet` built owns a ``layout_logits`` parameter
    of shape (1, D, h, w) and decodes from its softmax over D instead of the cost volume."""
    init, forward = DepthNet.__init__, DepthNet.forward

    def patched_init(self, *args, **kwargs) -> None:
        init(self, *args, **kwargs)
        if self.num_bins > 0:
            self.layout_logits = nn.Parameter(torch.zeros(1, self.num_bins, *grid))

    def patched_forward(self, image: torch.Tensor, cost_volume: torch.Tensor | None = None):
        if self.num_bins > 0 and cost_volume is not None:
            logits = self.layout_logits
            size = (image.shape[-2] // 4, image.shape[-1] // 4)
            if tuple(logits.shape[-2:]) != size:  # e.g. the coarse start's smaller frames
                logits = F.interpolate(logits, size=size, mode="bilinear", align_corners=False)
            cost_volume = torch.softmax(logits, dim=1).expand(image.shape[0], -1, -1, -1)
        return forward(self, image, cost_volume)

    DepthNet.__init__, DepthNet.forward = patched_init, patched_forward
    try:
        yield
    finally:
        DepthNet.__init__, DepthNet.forward = init, forward


def _grid(text: str) -> tuple[int, int]:
    h, _, w = text.partition("x")
    if not (h.isdigit() and w.isdigit()):
        raise argparse.ArgumentTypeError(f"--grid: expected HxW, e.g. 16x48, got {text!r}")
    return int(h), int(w)


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], add_help=True)
    parser.add_argument("--grid", type=_grid, required=True, help="matching grid HxW (frames / 4)")
    args, rest = parser.parse_known_args(argv)
    from benchmarks.synthetic_depth import main as synthetic_depth

    with layout_in_place_of_volume(args.grid):
        return synthetic_depth(rest)


if __name__ == "__main__":
    main()
