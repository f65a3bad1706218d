import pytest
import torch


@pytest.fixture(autouse=True)
def _one_thread():
    # results must not depend on the machine's core count
    torch.set_num_threads(1)
