"""Helpers of the benches whose figures are in bench/README.md."""
from __future__ import annotations
import torch


def test_linear_r2_is_held_out(load_bench):
    """bench/world_model_learning.py's read-out of q's change from p: near 1 where y is a
    linear map of x, near 0 (not the in-sample fit's positive share) where it is not."""
    r2 = load_bench("world_model_learning").linear_r2
    g = torch.Generator().manual_seed(0)
    x = torch.randn(4, 30, 6, 16, generator=g)
    w = torch.randn(16, 16, generator=g)
    y = x @ w + 0.1 * torch.randn(4, 30, 6, 16, generator=g)
    assert r2(x, y) > 0.99
    unrelated = torch.randn(4, 30, 6, 16, generator=g)
    # in-sample, 17 coefficients per output on 360 rows would explain ≈ 5 % of noise
    assert -0.15 < r2(x, unrelated) < 0.0
    assert r2(x[:1], y[:1]) != r2(x[:1], y[:1])          # one sequence: nothing held out
