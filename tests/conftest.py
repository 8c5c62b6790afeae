"""Shared test settings."""
import os
import tempfile

import pytest
from hypothesis import settings

# Property tests are reproducible: the same examples every run (derandomize), no example
# database left behind or replayed (database=None), and no per-example deadline, which a
# loaded machine would trip. Each test's own max_examples still applies.
settings.register_profile("ood-suite", derandomize=True, database=None, deadline=None)
settings.load_profile("ood-suite")

# The repository's committed results/ must not leak into the tests' stores (ood-eval and
# the leaderboard import it by default): every test, and every process it starts, sees
# an empty archive unless it names one.
os.environ["OOD_RESULTS_ARCHIVE"] = os.path.join(tempfile.mkdtemp(prefix="ood-archive-"),
                                                 "none")


@pytest.fixture(autouse=True)
def one_torch_thread():
    """Learner tests run on one torch thread: deterministic kernels, and no idle spinning
    threads starving the software renderer of the env tests."""
    import torch
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture
def donated_buffers_on():
    """Donated buffers on (torch's default outside Meta's builds) for one test: the case
    in which a compiled backward may run only once. A config patch, not monkeypatch:
    undoing a setattr on torch's config module deletes the entry."""
    import torch._functorch.config as functorch_config
    with functorch_config.patch(donated_buffer=True):
        yield


@pytest.fixture
def load_bench():
    """A script of bench/ as a module (bench/ is no package): ``load_bench("gpu_check")``."""
    import importlib.util
    import os

    def load(name: str):
        spec = importlib.util.spec_from_file_location(
            name, os.path.join(os.path.dirname(__file__), "..", "bench", f"{name}.py"))
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
        return module
    return load
