"""The planner tests run their small torch models on one thread: the CI's two cores are shared (by pytest-xdist
workers or by other jobs), and two torch threads fighting over them made these tests several times slower."""
import pytest
import torch


@pytest.fixture(autouse=True)
def _one_torch_thread():
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)
