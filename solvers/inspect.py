"""Inspect the CBF conditions of a learned barrier symbolically and numerically.

    python -m solvers.inspect --env racecar-8 [--barrier PATH] [--policy nominal] [--json]
    python -m solvers.inspect --env racecar-8 --barrier PATH --check   # exit 1 on a violation

Prints the robot's f(x) and g(x) as CasADi expressions, the state components that
L_f h and L_g h depend on, and the conditions

    R1   h(x) >= 0                                  on the demonstrations S_s
    R2'  h(x) < 0                                   on the dangerous set S_pd
    R3   (h(T(x, pi(x))) - h(x)) / dt + alpha h(x) >= 0   where h(x) >= 0 (the paper)

with their satisfaction rates and worst cases on the held-out sets and on rollouts of
the policy. It then searches for counterexamples to the continuous-time condition: one
agent-obstacle pair with h >= 0 where no admissible input satisfies it,

    m(x) = L_f h(x) + max_{u_min <= u <= u_max} L_g h(x) u + alpha h(x) < 0,

minimising m with ipopt (CasADi nlpsol) from many starts inside the box spanned by the
data, and prints the worst pair found and its margin.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import casadi as ca
import numpy as np
import torch

from cbfirl.barrier import Barrier, barrier_of_env, load_barrier, satisfaction
from cbfirl.cli import (
    Parser,
    add_deprecated_flag,
    check_choice,
    finite_float,
    guarded,
    progress_bar,
    seed_arg,
    writable_cache,
)
from cbfirl.config import UsageError
from cbfirl.data import DataConfig, load_or_generate
from cbfirl.envs import ENV_NAMES, BatchedEnv, make_env
from cbfirl.policies import check_policy, policy_factory
from cbfirl.rollout import check_episodes, initial_states, rollout
from solvers.qp_filter import FilterConfig
from solvers.symbolic import evaluate_batch, lie_derivatives, pairs_lie_function


def body_symbols(env: BatchedEnv, prefix: str) -> ca.SX:
    """Named symbols of one body: its robot state then its goal position."""
    robot = env.system.robot
    goal = [f"goal_{a}" for a in "xyz"[: robot.dim]]
    return ca.vertcat(*[ca.SX.sym(f"{prefix}{n}") for n in (*robot.state_names, *goal)])


def dynamics_text(env: BatchedEnv) -> dict[str, str]:
    """f and g of the agent and an obstacle's drift, as CasADi prints them.

    From the body-level CasADi forms of :class:`cbfirl.systems.FullSystem`: the robot's
    one definition, so nonlinear terms (sin theta, ...) print as they are.
    """
    system = env.system
    za, zo = body_symbols(env, "a."), body_symbols(env, "o.")
    n = system.robot.n
    g = system.g_casadi(ca.vertcat(za, ca.SX.zeros(system.nx - system.body_dim)))
    return {
        "agent_f": str(ca.simplify(system.agent_drift_casadi(za))[:n]),
        "agent_g": str(ca.simplify(g[:n, :])),
        "obstacle_f": str(ca.simplify(system.obstacle_drift_casadi(zo))[:n]),
    }


def pair_margin_expressions(env: BatchedEnv, barrier: Barrier):
    """Symbols z = [z_agent; z_obstacle] and one pair's h, L_f h and L_g h [1, nu] of z."""
    nb = env.system.body_dim
    z = ca.MX.sym("z", 2 * nb)
    h, lfh, lgh = pairs_lie_function(env.system, barrier, 1)(z[:nb], z[nb:])
    return z, h, lfh, lgh.T


def dependencies(env: BatchedEnv, barrier: Barrier) -> dict[str, list[str]]:
    """State components that L_f h and L_g h of one pair structurally depend on."""
    z, _, lfh, lgh = pair_margin_expressions(env, barrier)
    za, zo = body_symbols(env, "agent."), body_symbols(env, "obstacle.")
    names = [str(s) for s in ca.vertsplit(ca.vertcat(za, zo))]

    def used(expr):
        sparsity = ca.jacobian(expr, z).sparsity()
        cols = sorted({c for c in sparsity.get_col()})
        return [names[c] for c in cols]

    return {"Lfh": used(lfh), "Lgh": used(ca.vec(lgh))}


def rollout_r3(
    env_name: str, barrier: Barrier, policy: str, episodes: int, alpha: float, seed: int
):
    """The paper's discrete R3 on rollouts: rate over states with h >= 0 and the worst."""
    env = make_env(env_name, num_envs=episodes)
    x0 = initial_states(env_name, episodes, seed)
    r = rollout(env, policy_factory(policy)(env), x0, record=True)
    with torch.no_grad():
        h = barrier.h(r.states.reshape(-1, env.system.nx)).reshape(r.states.shape[:2])
    margin = (h[1:] - h[:-1]) / env.system.dt + alpha * h[:-1]
    inside = h[:-1] >= 0
    m = margin[inside]
    return {
        "states_with_h_nonneg": int(inside.sum()),
        "r3_rate": float((m >= 0).float().mean()) if m.numel() else float("nan"),
        "r3_worst": float(m.min()) if m.numel() else float("nan"),
        "collisions_per_episode": float(r.contacts.float().mean()),
    }


def search_counterexamples(
    env: BatchedEnv,
    barrier: Barrier,
    starts: np.ndarray,
    box: tuple[np.ndarray, np.ndarray],
    alpha: float,
    *,
    progress: bool = False,
) -> dict:
    """Minimise the best admissible margin m over pairs with h >= 0 (ipopt, many starts).

    max over the input box of L_g h u is sum_j u_max_j |L_g h_j|, written smoothly with
    t_j >= +-L_g h_j (so the NLP is smooth).
    """
    system = env.system
    nb, nu = system.body_dim, system.nu
    z, h, lfh, lgh = pair_margin_expressions(env, barrier)
    t = ca.MX.sym("t", nu)
    u_max = ca.DM(system.robot.u_max)
    objective = lfh + ca.dot(u_max, t) + alpha * h
    g = ca.vertcat(h, t - lgh.T, t + lgh.T)
    nlp = {"x": ca.vertcat(z, t), "f": objective, "g": g}
    solver = ca.nlpsol(
        "r3_counterexample",
        "ipopt",
        nlp,
        {
            "ipopt.print_level": 0,
            "print_time": 0,
            "ipopt.sb": "yes",
            "ipopt.hessian_approximation": "limited-memory",
            "ipopt.max_iter": 300,
        },
    )
    lo, hi = box
    lbx = np.r_[lo, np.zeros(nu)]
    ubx = np.r_[hi, np.full(nu, np.inf)]
    evaluate = ca.Function("margin", [z], [objective_at(z, h, lfh, lgh, u_max, alpha), h])
    best = None
    for z0 in progress_bar(starts, desc="counterexample search", enabled=progress, leave=False):
        t0 = np.abs(np.asarray(ca.Function("lgh", [z], [lgh])(z0)).ravel())
        sol = solver(x0=np.r_[z0, t0], lbx=lbx, ubx=ubx, lbg=0.0, ubg=np.inf)
        zs = np.asarray(sol["x"]).ravel()[: 2 * nb]
        m, hv = (float(v) for v in evaluate(zs))
        if hv >= -1e-6 and (best is None or m < best[0]):
            best = (m, zs, hv)
    if best is None:
        return {"starts": len(starts), "found": False}
    m, zs, hv = best
    return {
        "starts": len(starts),
        "found": m < 0,
        "worst_margin": m,
        "worst_h": hv,
        "worst_pair": {"agent": zs[:nb].tolist(), "obstacle": zs[nb:].tolist()},
    }


def objective_at(z, h, lfh, lgh, u_max, alpha):
    """The exact best admissible margin m (with |L_g h|, for evaluation, not for ipopt)."""
    return lfh + ca.dot(u_max, ca.fabs(lgh.T)) + alpha * h


def main(argv: list[str] | None = None) -> int:
    """Command-line entry point."""
    parser = Parser(
        prog="python -m solvers.inspect",
        description="Print the symbolic dynamics and CBF conditions of a barrier, check "
        "R1, R2' and R3 on data and rollouts, and search for counterexamples to R3.",
    )
    parser.add_argument("--env", required=True, help=f"environment: {', '.join(ENV_NAMES)}")
    parser.add_argument(
        "--barrier",
        type=Path,
        default=None,
        help="barrier checkpoint (default: train one on the cached data)",
    )
    parser.add_argument(
        "--policy",
        default="nominal",
        help="policy whose rollouts are checked for R3: nominal (default), expert, or a "
        "training checkpoint (PATH)",
    )
    alpha = {"dest": "alpha", "type": finite_float, "default": FilterConfig.alpha}
    parser.add_argument(
        "--filter.alpha",
        help="class-K gain of alpha(h) = alpha h in 1/s (default: the QP filter's, "
        f"{FilterConfig.alpha}; the QP filter's flag)",
        **alpha,
    )
    add_deprecated_flag(parser, "--alpha", "--filter.alpha", **alpha)
    parser.add_argument("--quiet", action="store_true", help="no progress report on stderr")
    parser.add_argument("--episodes", type=int, default=50, help="rollout episodes (default 50)")
    parser.add_argument(
        "--starts",
        type=int,
        default=24,
        help="ipopt starts of the counterexample search (default 24)",
    )
    parser.add_argument("--seed", type=seed_arg, default=0, help="seed of rollouts and starts")
    parser.add_argument("--json", action="store_true", help="print the report as JSON")
    parser.add_argument(
        "--check",
        action="store_true",
        help="exit 1, naming each, where a condition is violated (R1 or R2' on a held-out "
        "state, R3 on a rollout state, or a counterexample to R3 found): for CI",
    )
    args = parser.parse_args(argv)
    return guarded(lambda: _run(args))


def _run(args) -> int:
    check_choice(args.env, ENV_NAMES, "env")
    check_policy(args.policy, args.env)
    if args.episodes < 1 or args.starts < 1 or args.seed < 0:
        raise UsageError("--episodes and --starts must be positive, --seed non-negative")
    if args.alpha <= 0:
        raise UsageError(f"--filter.alpha must be positive, got {args.alpha}")
    check_episodes(args.env, args.episodes, steps=make_env(args.env).horizon)
    writable_cache()
    torch.set_num_threads(1)
    data = load_or_generate(DataConfig(env=args.env))
    if args.barrier is None:
        barrier = barrier_of_env(args.env, data)
    else:
        barrier, _ = load_barrier(args.barrier, env=args.env)
    report = inspect_barrier(args, data, barrier.double())
    if args.json:
        print(json.dumps(report, indent=1))
    else:
        print_report(report, args)
    if args.check and (failed := violations(report)):
        for line in failed:
            print(f"violated: {line}", file=sys.stderr)
        return 1
    return 0


def violations(report: dict) -> list[str]:
    """Each condition the report finds violated, in a line: what ``--check`` fails on."""
    ho, ro = report["heldout"], report["rollouts"]
    cs = report["counterexample_search"]
    failed = []
    if ho["r1_safe"] < 1:
        failed.append(f"R1 on {1 - ho['r1_safe']:.4%} of held-out safe states")
    if ho["r2_dangerous"] < 1:
        failed.append(f"R2' on {1 - ho['r2_dangerous']:.4%} of held-out dangerous states")
    if ro["states_with_h_nonneg"] and ro["r3_rate"] < 1:
        failed.append(f"R3 on {1 - ro['r3_rate']:.4%} of rollout states with h >= 0")
    if cs.get("found"):
        failed.append(f"R3: a counterexample, margin {cs['worst_margin']:.4f}")
    return failed


def inspect_barrier(args, data, barrier: Barrier) -> dict:
    """The report: dynamics, dependencies, conditions, their rates, the worst pair found."""
    env = make_env(args.env)
    report: dict = {"env": args.env, "alpha": args.alpha, "dynamics": dynamics_text(env)}
    report["depends_on"] = dependencies(env, barrier)
    report["conditions"] = {
        "R1": "h(x) >= 0 for x in S_s (demonstration states)",
        "R2'": "h(x) < 0 for x in S_pd (potentially dangerous states)",
        "R3": f"(h(T(x, pi(x))) - h(x)) / {env.system.dt} + {args.alpha} h(x) >= 0 where h(x) >= 0",
        "R3 (continuous, QP)": f"L_f h_k(x) + L_g h_k(x) u + {args.alpha} h_k(x) >= 0",
    }
    safe, danger = data.safe_heldout.double(), data.dangerous_heldout.double()
    with torch.no_grad():
        report["heldout"] = {
            **satisfaction(barrier, safe, danger),
            "worst_safe_h": float(barrier.h(safe).min()),
            "worst_dangerous_h": float(barrier.h(danger).max()),
        }
    # the best admissible margin on the held-out safe states, per nearest obstacle
    h, lfh, lgh = evaluate_batch(lie_derivatives(env.system, barrier), safe.numpy())
    m = lfh + np.abs(lgh) @ env.system.robot.u_max + args.alpha * h
    m_near = m[np.arange(len(m)), h.argmin(1)]
    report["heldout"]["r3_admissible_rate"] = float((m_near >= 0).mean())
    report["rollouts"] = rollout_r3(
        args.env, barrier, args.policy, args.episodes, args.alpha, args.seed
    )
    starts, box = search_starts(env, barrier, torch.cat([safe, danger]), args.starts, args.seed)
    report["counterexample_search"] = search_counterexamples(
        env, barrier, starts, box, args.alpha, progress=not args.quiet
    )
    return report


def search_starts(env: BatchedEnv, barrier: Barrier, states: torch.Tensor, n: int, seed: int):
    """``n`` starts of the search, and its box: the nearest pairs of ``states``, padded 10%."""
    nb = env.system.body_dim
    pool = states.numpy()
    zb = pool.reshape(len(pool), env.system.num_bodies, nb)
    with torch.no_grad():
        near = barrier(states).argmin(1).numpy()
    pairs = np.concatenate([zb[:, 0], zb[np.arange(len(pool)), near + 1]], axis=1)
    lo, hi = pairs.min(0), pairs.max(0)
    pad = 0.1 * (hi - lo) + 1e-6
    rng = np.random.default_rng(seed)
    return pairs[rng.choice(len(pairs), size=n, replace=False)], (lo - pad, hi + pad)


def print_report(report: dict, args) -> None:
    """The report as text."""
    env = make_env(args.env)
    print(f"== {args.env}: robot {env.system.robot.name}, dt = {env.system.dt}")
    d = report["dynamics"]
    print(f"agent    f(x) = {d['agent_f']}\n         g(x) = {d['agent_g']}")
    print(f"obstacle f(x) = {d['obstacle_f']}   (its nominal controller towards its goal)")
    print(f"L_f h_k depends on: {', '.join(report['depends_on']['Lfh'])}")
    print(f"L_g h_k depends on: {', '.join(report['depends_on']['Lgh'])}")
    for k, v in report["conditions"].items():
        print(f"{k:20s} {v}")
    ho = report["heldout"]
    print(
        f"held out: R1 {ho['r1_safe']:.4f} (worst h {ho['worst_safe_h']:.4f}), "
        f"R2' {ho['r2_dangerous']:.4f} (worst h {ho['worst_dangerous_h']:.4f}), "
        f"admissible R3 on safe states {ho['r3_admissible_rate']:.4f}"
    )
    ro = report["rollouts"]
    print(
        f"{args.policy} rollouts ({args.episodes} episodes): R3 {ro['r3_rate']:.4f} of "
        f"{ro['states_with_h_nonneg']} states with h >= 0, worst margin {ro['r3_worst']:.4f}"
    )
    cs = report["counterexample_search"]
    if cs.get("worst_margin") is None:
        print(f"counterexample search ({cs['starts']} starts): no start converged with h >= 0")
        return
    verdict = "COUNTEREXAMPLE to R3" if cs["found"] else "no counterexample"
    print(
        f"counterexample search ({cs['starts']} starts): {verdict}; worst margin "
        f"{cs['worst_margin']:.4f} at h = {cs['worst_h']:.4f}"
    )
    print(f"  agent    {np.round(cs['worst_pair']['agent'], 4).tolist()}")
    print(f"  obstacle {np.round(cs['worst_pair']['obstacle'], 4).tolist()}")


if __name__ == "__main__":
    sys.exit(main())
