"""Shared test settings."""
import pytest


@pytest.fixture(autouse=True)
def one_torch_thread():
    """Learner tests run on one torch thread: deterministic kernels, and no idle spinning
    threads starving the software renderer of the env tests."""
    import torch
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)
