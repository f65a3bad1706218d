"""Counterexample-guided retraining: the counterexamples found are trained away, round by round."""

import copy
import json

import numpy as np
import pytest
import torch

from cbfirl import barrier as barrier_cli
from cbfirl.barrier import BarrierConfig, certified, make_barrier, train_barrier
from cbfirl.barrier.pair import pair_dynamics
from cbfirl.data import DataConfig, load_or_generate
from cbfirl.envs import get_setting, make_env
from solvers.certify import ConstantRates, PairDynamics, racecar_pair
from solvers.certify_reference import braking_barrier
from solvers.config import UsageError

SMALL = DataConfig(env="racecar-8", episodes=8, heldout_episodes=4, num_states=128)
QUICK = certified.CertifyConfig(boxes=20_000, depth=24, rounds=1, steps=300)


def _shortfall(system, barrier, condition, q):
    """How far the points miss their condition: h + gamma on R1's, gamma - m on R3's."""
    barrier = copy.deepcopy(barrier).double()
    h, m = certified.margin_at(system, barrier, q, pair_dynamics(system, barrier), QUICK)
    miss = h + 0.05 if condition == "R1" else 0.05 - m
    return torch.relu(miss).mean().item()


def test_a_round_of_retraining_shrinks_the_counterexamples_shortfall(tmp_path, monkeypatch):
    monkeypatch.setenv("CBFIRL_CACHE", str(tmp_path / "cache"))
    data = load_or_generate(SMALL)
    system = make_env("racecar-8").system
    radius = get_setting("racecar-8").collision_radius
    torch.manual_seed(0)
    barrier = train_barrier(system, radius, data.safe, data.dangerous,
                            config=BarrierConfig(steps=200))  # fmt: skip
    before = certified.certificate(system, data, barrier, QUICK)
    found = {c: torch.tensor(r["counterexamples"], dtype=torch.float64)
             for c, r in before.items() if r["counterexamples"]}  # fmt: skip
    assert found  # a barrier trained this little has counterexamples
    if "R3" in found:  # a pair that collides whatever the input is trained to h < 0, as R1's
        lost = certified._doomed(found["R3"], pair_dynamics(system, barrier))
        found["R1"] = torch.cat([found.get("R1", found["R3"][:0]), found["R3"][lost]])
        found["R3"] = found["R3"][~lost]
    found = {c: q for c, q in found.items() if len(q)}
    missed = {c: _shortfall(system, barrier, c, q) for c, q in found.items()}
    barrier, rows = certified.certified_training(system, data, barrier, QUICK, margin=0.05,
                                                 batch_size=256)  # fmt: skip
    assert [r["round"] for r in rows] == [0, 1]
    for c, q in found.items():  # trained on them: they miss their condition by less
        assert _shortfall(system, barrier, c, q) < missed[c], c
    for key in ("R1_certified_share", "R3_certified_share", "safe_set_share", "r1_safe",
                "r2_dangerous"):  # fmt: skip
        assert 0 <= rows[-1][key] <= 1


def test_a_pair_colliding_whatever_the_input_is_told_apart():
    """Where :func:`solvers.certify.doomed` applies (a double integrator's pair) and where not."""
    a, b = np.zeros((4, 4)), np.zeros((4, 2))
    a[0, 2] = a[1, 3] = b[2, 0] = b[3, 1] = 1.0
    racecar = racecar_pair(a, b, np.full(2, 2.0), radius=0.07)
    w = torch.tensor([[0.1, 0.0, -1.0, 0.0],    # head-on, close and fast
                      [1.0, 1.0, 0.1, 0.1]])    # far, moving apart  # fmt: skip
    assert certified._doomed(w, racecar).tolist() == [True, False]
    other = PairDynamics(a, ConstantRates(2 * b), racecar.u_max, racecar.pos, racecar.vel, 0.07)
    assert certified._doomed(w, other).tolist() == [False, False]


def test_the_command_writes_its_rounds(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("CBFIRL_CACHE", str(tmp_path / "cache"))
    monkeypatch.setattr(barrier_cli, "DataConfig", lambda env: SMALL)
    out = tmp_path / "b.pt"
    args = ["--env", "racecar-8", "--out", str(out), "--steps", "100", "--quiet", "--certify",
            "--certify.boxes", "5000", "--certify.depth", "16", "--certify.rounds", "1",
            "--certify.steps", "50"]  # fmt: skip
    assert barrier_cli.main(args) == 0
    text = capsys.readouterr().out
    assert "round 0: R1" in text and "round 1: R1" in text
    rows = [json.loads(r) for r in out.with_suffix(".certify.jsonl").read_text().splitlines()]
    assert [r["round"] for r in rows] == [0, 1] and out.exists()


def test_a_barrier_it_cannot_bound_is_refused_before_training(tmp_path, capsys, exit_code):
    out = tmp_path / "b.pt"
    args = ["--env", "racecar-8", "--out", str(out), "--certify", "--variant", "positions"]
    assert exit_code(barrier_cli.main, args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["error: --certify: the barrier must be cbfirl.barrier.Barrier's tanh network"]
    assert not out.exists()
    assert exit_code(barrier_cli.main, ["--env", "racecar-8", "--out", str(out),
                                        "--certify.rounds", "2"]) == 2  # fmt: skip
    assert "is read only with --certify" in capsys.readouterr().err


def test_the_reference_barrier_is_the_learned_form_fitted_to_the_braking_barrier(tmp_path,
                                                                                 monkeypatch):
    monkeypatch.setenv("CBFIRL_CACHE", str(tmp_path / "cache"))
    data = load_or_generate(SMALL)
    system = make_env("racecar-8").system
    radius = get_setting("racecar-8").collision_radius
    form = train_barrier(system, radius, data.safe, data.dangerous, config=BarrierConfig(steps=5))
    config = certified.ReferenceConfig(steps=300)
    fitted, loss = certified.reference_barrier(system, data, form, config, margin=0.1)
    assert type(fitted) is type(form) and torch.equal(fitted.scale, form.scale)
    assert fitted.state_dict().keys() == form.state_dict().keys()
    assert not torch.equal(fitted.net[0].weight, form.net[0].weight)  # refitted, form untouched
    _, target = braking_barrier(radius, c=config.c, floor=config.floor, delta=config.delta,
                                cap=config.cap)  # fmt: skip
    q = torch.tensor([[0.5, 0.0, 0.0, 0.0], [0.05, 0.0, 0.0, 0.0], [0.3, 0.0, -0.9, 0.0]])
    h, expected = certified.pair_value(fitted)(q), target(q.double())
    assert loss < 0.01 and (expected > 0).tolist() == [True, False, False]
    # safe far off at rest, not in contact, nor closing fast
    assert (h > 0).tolist() == [True, False, False]
    unicycle = make_env("unicycle-8").system
    with pytest.raises(UsageError, match="planar double integrator"):
        certified.reference_barrier(unicycle, data, make_barrier(
            unicycle, radius, BarrierConfig()), config, margin=0.1)
