"""What Adam's step ratio says about a gradient: the median ``|Δθ|/lr`` by signal-to-noise ratio.

The training diagnostics log each module's step ratio, the median over its elements of
``|Δθ| / lr`` for one Adam step (``docs/design.md``: diagnostics). Once the bias corrections have
faded, that ratio is ``|m̂| / (√v̂ + eps)`` and depends on how consistent an element's gradient is
from step to step, not on its size (above eps). This script simulates it for gradients
``g_t = μ + σ·ξ_t`` (ξ standard normal, independent per step and element) at Adam's default
β₁ = 0.9, β₂ = 0.999 and reports the median ratio per ``μ/σ``: the floor a pure-noise gradient
(μ = 0) keeps, and the consistency a given ratio needs.

    python -m benchmarks.tools.adam_step_floor [--snr 0 0.1 0.2 0.3 0.5 1] [--steps 1000] [--out F.json]

CPU, about a second; no network is involved.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch


def median_step_ratio(
    snr: float, steps: int = 1000, elements: int = 20000, beta1: float = 0.9, beta2: float = 0.999,
    eps: float = 1e-8, seed: int = 0,
) -> float:  # fmt: skip
    """Median over ``elements`` of ``|Δθ_T| / lr`` at step ``T = steps`` of Adam on ``snr + ξ_t``.

    Args:
        snr: μ/σ of each element's gradient (σ = 1); steps: the step reported (≥ 1);
        beta1, beta2, eps: Adam's settings (``torch.optim.Adam``'s update, by hand).

    Returns:
        The median ratio (dimensionless; 1 for a gradient that never changes).
    """
    if steps < 1 or elements < 1:
        raise ValueError(f"steps and elements must be ≥ 1 (got {steps}, {elements})")
    g = torch.Generator().manual_seed(seed)
    m = torch.zeros(elements, dtype=torch.float64)
    v = torch.zeros_like(m)
    for _ in range(steps):
        grad = snr + torch.randn(elements, generator=g, dtype=torch.float64)
        m.mul_(beta1).add_(grad, alpha=1 - beta1)
        v.mul_(beta2).addcmul_(grad, grad, value=1 - beta2)
    m_hat = m / (1 - beta1**steps)
    v_hat = v / (1 - beta2**steps)
    return float((m_hat / (v_hat.sqrt() + eps)).abs().median())


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--snr", type=float, nargs="+", default=[0.0, 0.1, 0.2, 0.3, 0.5, 1.0])
    parser.add_argument("--steps", type=int, default=1000)
    parser.add_argument("--elements", type=int, default=20000)
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args(argv)
    rows = [
        {"snr": snr, "median_step_ratio": median_step_ratio(snr, args.steps, args.elements)}
        for snr in args.snr
    ]
    print(f"Adam (beta1 0.9, beta2 0.999), step {args.steps}, {args.elements} elements")
    print("mu/sigma   median |dtheta|/lr")
    for row in rows:
        print(f"{row['snr']:8.2f}   {row['median_step_ratio']:.3f}")
    record = {"steps": args.steps, "elements": args.elements, "beta1": 0.9, "beta2": 0.999, "rows": rows}
    if args.out is not None:
        args.out.write_text(json.dumps(record, indent=1) + "\n")
    return record


if __name__ == "__main__":
    main()
