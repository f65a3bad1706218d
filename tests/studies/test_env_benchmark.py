import json

import pytest

from studies import env_benchmark


def test_small_run(capsys):
    args = ["--envs", "racecar-8", "--batch-sizes", "1", "4", "--steps", "3", "--repeats", "1"]
    assert env_benchmark.main([*args, "--json"]) == 0
    (row,) = json.loads(capsys.readouterr().out)
    keys = {"numpy_loop", "numpy_loop_episodes", "torch_B1", "torch_B4", "torch_B4_episodes"}
    keys |= {"reset_B1_ms", "reset_B4_ms"}
    assert row["env"] == "racecar-8" and keys <= set(row)
    assert all(v > 0 for k, v in row.items() if k != "env")


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--envs", "boat"], "invalid choice"),
        (["--batch-sizes", "0"], "must be positive"),
        (["--steps", "x"], "invalid int value"),
    ],
)
def test_bad_input_is_one_line_exit_2(args, message, capsys, exit_code):
    assert exit_code(env_benchmark.main, args) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1
