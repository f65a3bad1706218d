import pytest

from cbfirl.config import UsageError
from studies.command import parse_seeds


@pytest.mark.parametrize(("text", "seeds"), [("3", [1, 2, 3]), ("2,7", [2, 7]), ("1", [1])])
def test_parse_seeds(text, seeds):
    assert parse_seeds(text) == seeds


@pytest.mark.parametrize("text", ["0", "-2", "1,1", "x", "1,,2"])
def test_parse_seeds_rejects(text):
    with pytest.raises(UsageError, match="--seeds"):
        parse_seeds(text)
