import pytest

from cbfirl.config import UsageError
from cbfirl.envs import ENV_NAMES
from studies.command import choose, parse_seeds


@pytest.mark.parametrize(("text", "seeds"), [("3", [1, 2, 3]), ("2,7", [2, 7]), ("1", [1])])
def test_parse_seeds(text, seeds):
    assert parse_seeds(text) == seeds


@pytest.mark.parametrize("text", ["0", "-2", "1,1", "x", "1,,2"])
def test_parse_seeds_rejects(text):
    with pytest.raises(UsageError, match="--seeds"):
        parse_seeds(text)


def test_envs_are_chosen_in_registry_order_and_variants_kept_after_them():
    chosen = choose("racecar-8:behaviour=pursuit,drone-32,racecar-8", ENV_NAMES, "env")
    assert chosen == ["racecar-8", "drone-32", "racecar-8:behaviour=pursuit"]
    with pytest.raises(UsageError, match="unknown env option 'speed'"):
        choose("racecar-8:speed=3", ENV_NAMES, "env")
    with pytest.raises(UsageError, match="unknown method 'x'"):
        choose("x", ("airl", "cbfirl"), "method")
