import pytest
import torch


@pytest.fixture(autouse=True)
def _one_thread():
    # results must not depend on the machine's core count
    torch.set_num_threads(1)


@pytest.fixture
def exit_code():
    """Run a command's ``main``: its exit status, whether it returns it or exits."""

    def run(main, args) -> int:
        try:
            return main(args)
        except SystemExit as e:  # argparse exits on a bad command line
            return e.code

    return run


@pytest.fixture
def same_checkpoint():
    """Assert that two checkpoints hold the same values, tensors bit for bit."""
    return _assert_same_checkpoint


def _assert_same_checkpoint(a, b, path="checkpoint"):
    """Two checkpoints hold the same values, tensors bit for bit (versions aside)."""
    if isinstance(a, torch.Tensor):
        assert isinstance(b, torch.Tensor) and a.dtype == b.dtype and torch.equal(a, b), path
    elif isinstance(a, dict):
        skip = {"versions"}  # what made it
        keys = set(a) - skip
        assert keys == set(b) - skip, path
        for k in keys:
            _assert_same_checkpoint(a[k], b[k], f"{path}.{k}")
    elif isinstance(a, list | tuple):
        assert len(a) == len(b), path
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            _assert_same_checkpoint(x, y, f"{path}[{i}]")
    else:
        assert a == b, path
