"""Shared test settings."""

import pytest
import torch


@pytest.fixture(autouse=True, scope="session")
def one_torch_thread():
    # The tests' networks are tiny and the build machine has 2 shared cores: a second OpenMP
    # thread mostly spins against other processes (measured 5-25x slower steps when loaded).
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)
