import pytest

from studies import runner


@pytest.fixture
def nothing_runs(monkeypatch):
    """Call it, and from then on any node the runner would execute fails the test.

    For the rerun of a finished study, which must only re-render from the cache.
    """

    def forbid(allow: tuple[str, ...] = ()) -> None:
        """``allow``: the kinds of node that may still run (evaluations, say)."""
        execute = runner.execute

        def must_not_run(node, cache, inputs):
            if node.kind in allow:
                return execute(node, cache, inputs)
            raise AssertionError(f"{node.name} ran again")

        monkeypatch.setattr(runner, "execute", must_not_run)

    return forbid
