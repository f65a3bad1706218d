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
