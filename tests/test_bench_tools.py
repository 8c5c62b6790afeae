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


def test_adapt_ablation_starts_from_the_stored_pretraining_only_in_scratch(
        tmp_path, load_bench, monkeypatch):
    """bench/dreamsac_adapt_ablation.py: the variant reuses the unmodified job's first
    stage (the same phase summary), runs its own later stages, and writes nothing into
    the runs directory the pretraining came from; without that stored stage it refuses."""
    import os

    import pytest
    from ood_suite.evaluator.protocols import JobRequest, resolve
    from ood_suite.evaluator.runner import RunOptions, run_job
    from test_evaluator_helpers import ENV_A, tiny

    bench = load_bench("dreamsac_adapt_ablation")
    base = resolve(JobRequest("random", ENV_A, "zeroshot-a", "smoke", 3, tiny()))
    variant = resolve(JobRequest("random", ENV_A, "zeroshot-a", "smoke", 3,
                                 tiny(batch_size=2)))
    runs = tmp_path / "runs"
    with pytest.raises(FileNotFoundError, match="no stored pretrain"):
        bench.run_from_pretraining(base, variant, str(runs))
    ref = run_job(base, RunOptions(runs_dir=str(runs), tensorboard=False))
    before = sorted(os.listdir(runs / "cache"))
    scratch = tmp_path / "scratch"
    out, key = bench.run_from_pretraining(base, variant, str(runs), str(scratch))
    assert key in before and sorted(os.listdir(runs / "cache")) == before
    first, ref_first = dict(out["phases"][0]), dict(ref["phases"][0])
    assert first.pop("cached") and first.pop("cache_key") != key
    assert first == {k: v for k, v in ref_first.items() if k != "cached"}
    assert not out["phases"][1]["cached"]
    assert out["metrics"]["episodes"] == ref["metrics"]["episodes"]
    # without a scratch directory it runs in a temporary one and removes it
    temp = tmp_path / "temp"
    monkeypatch.setattr(bench.tempfile, "mkdtemp", lambda **kw: (temp.mkdir(), str(temp))[1])
    again, _ = bench.run_from_pretraining(base, variant, str(runs))
    assert again["metrics"] == out["metrics"] and not temp.exists()
