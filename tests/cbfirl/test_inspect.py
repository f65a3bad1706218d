import json

import numpy as np
import pytest
import torch

from cbfirl import inspect as inspect_cli
from cbfirl.barrier import Barrier, PositionBarrier, load_barrier, satisfaction, save_barrier
from cbfirl.barrier import pair as pair_module
from cbfirl.data import DataConfig, load_or_generate
from cbfirl.envs import make_env
from solvers.certify import Search, certify
from solvers.inspect import search_counterexamples, search_starts

SMALL = DataConfig(env="racecar-8", episodes=8, heldout_episodes=4, num_states=128)


@pytest.fixture()
def small_data(tmp_path, monkeypatch):
    # a small dataset stands in for the default one, so the test stays fast
    monkeypatch.setenv("CBFIRL_CACHE", str(tmp_path / "cache"))
    monkeypatch.setattr(inspect_cli, "DataConfig", lambda env: SMALL)
    torch.manual_seed(0)
    env = make_env("racecar-8")
    path = tmp_path / "b.pt"
    save_barrier(Barrier(env.system), path, env="racecar-8")
    return path


def test_report(small_data, capsys):
    args = [
        "--env",
        "racecar-8",
        "--barrier",
        str(small_data),
        "--episodes",
        "4",
        "--starts",
        "3",
        "--json",
    ]
    assert inspect_cli.main(args) == 0
    report = json.loads(capsys.readouterr().out)
    assert "a.vx" in report["dynamics"]["agent_f"]
    # velocities reach L_g h; the goals move obstacles, so they reach L_f h only
    assert "agent.vx" in report["depends_on"]["Lgh"]
    assert "obstacle.goal_x" in report["depends_on"]["Lfh"]
    assert "obstacle.goal_x" not in report["depends_on"]["Lgh"]
    assert "agent.goal_x" not in report["depends_on"]["Lfh"]
    assert report["counterexample_search"]["starts"] == 3
    # the rates, recomputed here with torch autograd instead of CasADi
    data = load_or_generate(SMALL)
    barrier = load_barrier(small_data)[0].double()
    safe, danger = data.safe_heldout.double(), data.dangerous_heldout.double()
    rates = satisfaction(barrier, safe, danger)
    assert report["heldout"]["r1_safe"] == rates["r1_safe"]
    assert report["heldout"]["r2_dangerous"] == rates["r2_dangerous"]
    system, alpha = make_env("racecar-8").system, report["alpha"]
    x = safe.clone().requires_grad_(True)
    hk = barrier(x)
    nearest = hk.detach().argmin(1)
    h = hk.gather(1, nearest[:, None]).squeeze(1)
    (grad,) = torch.autograd.grad(h.sum(), x)
    with torch.no_grad():
        lfh = (grad * system.f(safe)).sum(-1)
        lgh = torch.einsum("bx,bxu->bu", grad, system.g(safe))
        u_max = torch.as_tensor(system.robot.u_max, dtype=torch.float64)
        margin = lfh + lgh.abs() @ u_max + alpha * h
    expected = (margin >= 0).double().mean().item()
    assert report["heldout"]["r3_admissible_rate"] == pytest.approx(expected, abs=1.5 / len(safe))


@pytest.mark.parametrize(
    "args,message",
    [
        (["--env", "boat"], "valid: racecar-8"),
        (["--env", "racecar-8", "--policy", "magic"], "unknown policy"),
        (["--env", "racecar-8", "--starts", "0"], "positive"),
        (["--env", "racecar-8", "--filter.alpha", "-1"], "--filter.alpha must be positive"),
        (["--env", "racecar-8", "--filter.alpha", "nan"], "invalid finite float value"),
        (["--env", "racecar-8", "--episodes", "x"], "invalid int value"),
    ],
)
def test_bad_input(args, message, capsys, exit_code):
    assert exit_code(inspect_cli.main, args) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1


def test_missing_barrier(small_data, tmp_path, capsys):
    assert inspect_cli.main(["--env", "racecar-8", "--barrier", str(tmp_path / "no.pt")]) == 2
    assert "cannot load barrier" in capsys.readouterr().err


CLEAN = {
    "heldout": {"r1_safe": 1.0, "r2_dangerous": 1.0},
    "rollouts": {"r3_rate": 1.0, "states_with_h_nonneg": 10},
    "counterexample_search": {"found": False, "worst_margin": 0.2},
}


def test_violations_name_each_violated_condition():
    assert inspect_cli.violations(CLEAN) == []
    bad = {
        "heldout": {"r1_safe": 0.99, "r2_dangerous": 0.5},
        "rollouts": {"r3_rate": 0.9, "states_with_h_nonneg": 10},
        "counterexample_search": {"found": True, "worst_margin": -0.25},
    }
    assert inspect_cli.violations(bad) == [
        "R1 on 1.0000% of held-out safe states",
        "R2' on 50.0000% of held-out dangerous states",
        "R3 on 10.0000% of rollout states with h >= 0",
        "R3: a counterexample, margin -0.2500",
    ]
    no_states = {**CLEAN, "rollouts": {"r3_rate": 0.0, "states_with_h_nonneg": 0}}
    assert inspect_cli.violations(no_states) == []  # no state to check R3 on


def test_check_exits_1_on_a_violated_condition(small_data, capsys):
    args = ["--env", "racecar-8", "--barrier", str(small_data), "--episodes", "2"]
    args += ["--starts", "2", "--json", "--quiet"]
    assert inspect_cli.main(args) == 0  # inspection alone reports, whatever it finds
    report = json.loads(capsys.readouterr().out)
    failed = inspect_cli.violations(report)
    assert failed  # an untrained barrier violates R1 or R2' on the held-out sets
    assert inspect_cli.main([*args, "--check"]) == 1
    err = capsys.readouterr().err.splitlines()
    assert err == [f"violated: {line}" for line in failed]


def test_the_old_alpha_flag_still_works_with_a_notice(capsys, exit_code):
    assert exit_code(inspect_cli.main, ["--env", "racecar-8", "--alpha", "-1"]) == 2
    err = capsys.readouterr().err.splitlines()
    assert err == [
        "notice: --alpha is now --filter.alpha; the old spelling goes in the next release",
        "error: --filter.alpha must be positive, got -1.0",
    ]


def test_report_on_the_unicycle_shows_its_nonlinear_model(tmp_path, monkeypatch, capsys):
    small = DataConfig(env="unicycle-8", episodes=8, heldout_episodes=4, num_states=128)
    monkeypatch.setenv("CBFIRL_CACHE", str(tmp_path / "cache"))
    monkeypatch.setattr(inspect_cli, "DataConfig", lambda env: small)
    torch.manual_seed(0)
    path = tmp_path / "b.pt"
    save_barrier(Barrier(make_env("unicycle-8").system), path, env="unicycle-8")
    args = ["--env", "unicycle-8", "--barrier", str(path), "--episodes", "2", "--starts", "2"]
    assert inspect_cli.main([*args, "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert "cos(a.theta)" in report["dynamics"]["agent_f"]
    # the heading turns the input's effect on h: L_g h depends on theta
    assert "agent.theta" in report["depends_on"]["Lgh"]
    assert "obstacle.goal_x" in report["depends_on"]["Lfh"]
    for key in ("r1_safe", "r2_dangerous", "r3_admissible_rate"):
        assert 0.0 <= report["heldout"][key] <= 1.0


def test_certify_writes_a_certificate_and_check_fails_where_it_is_not_one(
    small_data, tmp_path, capsys
):
    out = tmp_path / "cert.json"
    args = ["--env", "racecar-8", "--barrier", str(small_data), "--episodes", "2", "--starts",
            "2", "--quiet", "--certify", "--certify-boxes", "20000",
            "--certify-out", str(out)]  # fmt: skip
    assert inspect_cli.main(args) == 0
    text = capsys.readouterr().out
    assert "R1 (unsafe excluded" in text and "R3 (forward invariance" in text
    cert = json.loads(out.read_text())
    boxes = np.load(out.with_suffix(".boxes.npz"))
    for name, c in cert["conditions"].items():
        shares = c["certified_share"] + c["refuted_share"] + c["undecided_share"]
        assert shares == pytest.approx(1.0)
        assert len(boxes[f"{name}.certified.lo"]) == len(boxes[f"{name}.certified.hi"])
        assert c["verdict"] in ("certified", "refuted", "undecided")
    # an untrained barrier is no certificate: --check names the conditions
    assert inspect_cli.main([*args, "--check"]) == 1
    err = capsys.readouterr().err
    assert "violated: certificate: R3 (forward invariance" in err


def test_certify_under_the_known_model_adds_the_obstacles_goal_to_the_domain(
    small_data, tmp_path, capsys
):
    out = tmp_path / "cert.json"
    args = ["--env", "racecar-8", "--barrier", str(small_data), "--episodes", "2", "--starts",
            "2", "--quiet", "--certify", "--certify-model", "known", "--certify-boxes", "5000",
            "--certify-out", str(out)]  # fmt: skip
    assert inspect_cli.main(args) == 0
    assert "certificate (known obstacles" in capsys.readouterr().out
    cert = json.loads(out.read_text())
    assert cert["obstacle_model"] == "known" and cert["doomed_states"] is None
    assert len(cert["conditions"]["R3"]["domain"][0]) == 8  # q and r = s_a - P g_o
    assert cert["coordinates"]["r"][0] == "agent.px - P goal_obstacle"


def test_the_ipopt_counterexamples_lie_where_the_verifier_has_no_certificate(small_data):
    data = load_or_generate(SMALL)
    barrier = load_barrier(small_data)[0].double()
    system = make_env("racecar-8").system
    starts, box = search_starts(system, barrier, data.safe_heldout.double(), 12, 0)
    found = search_counterexamples(system, barrier, starts, box, 5.0)
    assert found["found"]  # an untrained barrier has them
    n = system.robot.n
    pair = found["worst_pair"]
    q = np.asarray(pair["obstacle"])[:n] - np.asarray(pair["agent"])[:n]
    lo, hi = pair_module.pair_domain(system, data, 0.1)
    domain = (np.minimum(lo, q - 0.01), np.maximum(hi, q + 0.01))  # the point in the domain
    bounds, h = pair_module.pair_functions(system, barrier)
    dyn = pair_module.pair_dynamics(system, barrier, data, 0.1)
    result = certify("R3", bounds, h, dyn, domain, alpha=5.0, search=Search(depth=24,
                     max_boxes=50_000))  # fmt: skip

    def holding(kind):
        b_lo, b_hi = result["boxes"][kind]
        return ((b_lo <= q) & (q <= b_hi)).all(1).any()

    assert not holding("certified") and (holding("refuted") or holding("undecided"))


def test_a_barrier_without_a_symbolic_form_is_one_line(tmp_path, monkeypatch, capsys, exit_code):
    monkeypatch.setenv("CBFIRL_CACHE", str(tmp_path / "cache"))
    monkeypatch.setattr(inspect_cli, "DataConfig", lambda env: SMALL)
    path = tmp_path / "b.pt"
    save_barrier(PositionBarrier(make_env("racecar-8").system), path, env="racecar-8")
    args = ["--env", "racecar-8", "--barrier", str(path), "--episodes", "2", "--starts", "2",
            "--quiet", "--certify"]  # fmt: skip
    assert exit_code(inspect_cli.main, args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["error: --barrier: a PositionBarrier has no CasADi form, which the "
                   "inspection's symbolic Lie derivatives need"]  # fmt: skip
