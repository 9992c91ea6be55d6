import pytest
import torch


@pytest.fixture(autouse=True)
def _one_thread():
    """Tests share 2 cores with each other and CI; keep torch to one thread per test."""
    torch.set_num_threads(1)
    yield
