import pytest

from cbfirl.envs import ENV_NAMES, PAPER_ENVS
from solvers.config import UsageError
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


def test_a_study_on_other_envs_writes_to_a_folder_of_its_own():
    from studies.command import default_out
    from studies.profiles import PROFILES, ROOT

    smoke, paper = PROFILES["smoke"], PROFILES["paper"]
    mine = ["racecar-8"]
    assert default_out("ablation", "smoke", smoke, PAPER_ENVS, PAPER_ENVS) == ROOT / smoke.out
    assert default_out("ablation", "paper", paper, PAPER_ENVS, PAPER_ENVS) == ROOT
    assert default_out("ablation", "smoke", smoke, mine, PAPER_ENVS) == (
        ROOT / "runs" / "ablation-smoke-racecar-8"
    )
    assert default_out("ablation", "paper", paper, mine, PAPER_ENVS) == (
        ROOT / "runs" / "ablation-paper-racecar-8"
    )  # the committed tables are the paper envs' only
    variant = default_out("fidelity", "smoke", smoke, ["racecar-8:behaviour=noisy"], mine)
    other = default_out("fidelity", "smoke", smoke, ["racecar-8:behaviour=pursuit"], mine)
    assert variant.name.startswith("fidelity-smoke-envs-") and variant != other


def test_a_study_says_last_which_filtered_results_are_largely_unsolved():
    from collections import namedtuple

    from studies.command import unsolved_warnings

    node = namedtuple("node", "name")
    nodes = [node(n) for n in ("airl-s1", "airl+qp-s1", "airl+qp-s2", "old")]
    results = {
        nodes[0]: {"unsolved_fraction": None},  # no filter
        nodes[1]: {"unsolved_fraction": 0.005},  # within the limit
        nodes[2]: {"unsolved_fraction": 0.4},
        nodes[3]: {},  # a result cached before the field
    }
    (line,) = unsolved_warnings(nodes, results)
    assert line.startswith("warning: airl+qp-s2: the filter left 40.0% of states unsolved")
