"""Inspect the CBF conditions of a learned barrier symbolically and numerically.

    python -m cbfirl.inspect --env racecar-8 [--barrier PATH] [--policy nominal] [--json]
    python -m cbfirl.inspect --env racecar-8 --barrier PATH --check   # exit 1 on a violation
    python -m cbfirl.inspect --env racecar-8 --barrier PATH --certify # a sound certificate

Prints the robot's f(x) and g(x) as CasADi expressions, the state components that
L_f h and L_g h depend on, and the conditions

    R1   h(x) >= 0                                  on the demonstrations S_s
    R2'  h(x) < 0                                   on the dangerous set S_pd
    R3   (h(T(x, pi(x))) - h(x)) / dt + alpha h(x) >= 0   where h(x) >= 0 (the paper)

with their satisfaction rates and worst cases on the held-out sets and on rollouts of
the policy. It then searches for counterexamples to the continuous-time condition
(:mod:`solvers.inspect`): one agent-obstacle pair with h >= 0 where no admissible input
satisfies it, and prints the worst pair found and its margin. With ``--certify`` it proves
or refutes R1 (h < 0 on the collision set) and the continuous R3 for one agent-obstacle
pair over the box of relative states the demonstrations span, widened by
``--certify-margin`` (:mod:`solvers.certify`: branch and bound with interval bounds of h and
of its gradient), prints each condition's verdict, certified share and time, and writes
the certificate with every box to ``--certify-out``.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import torch

from cbfirl.barrier import Barrier, barrier_of_env, load_barrier, satisfaction
from cbfirl.barrier.certified import CertifyConfig
from cbfirl.barrier.certified import certificate as barrier_certificate
from cbfirl.barrier.pair import coordinates as pair_coordinates
from cbfirl.barrier.pair import doomed_states, pair_dynamics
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
from cbfirl.data import DataConfig, load_or_generate
from cbfirl.envs import ENV_NAMES, make_env
from cbfirl.io import write_atomic, write_text_atomic
from cbfirl.policies import check_policy, policy_factory
from cbfirl.rollout import check_episodes, initial_states, rollout
from solvers.certify import (
    MEANINGS,
    PairDynamics,
    save_boxes,
    share_text,
    summary,
)
from solvers.config import UsageError
from solvers.inspect import (
    admissible_margin,
    dependencies,
    dynamics_text,
    search_counterexamples,
    search_starts,
)
from solvers.qp_filter import FilterConfig
from solvers.symbolic import evaluate_batch, lie_derivatives


def main(argv: list[str] | None = None) -> int:
    """Command-line entry point."""
    parser = Parser(
        prog="python -m cbfirl.inspect",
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
    _add_certify_arguments(parser)
    args = parser.parse_args(argv)
    return guarded(lambda: _run(args))


def _add_certify_arguments(parser) -> None:
    parser.add_argument(
        "--certify",
        action="store_true",
        help="prove or refute R1 and the continuous R3 for one agent-obstacle pair over the "
        "box of relative states of the demonstrations (solvers.certify), and write the "
        "certificate with its boxes to --certify-out; with --check, a condition not "
        "certified fails",
    )
    parser.add_argument(
        "--certify-model",
        choices=("constant-velocity", "bounded", "known"),
        default="constant-velocity",
        help="the obstacle model the certificate assumes: constant-velocity (default), "
        "bounded (any acceleration up to the QP filter's a_max) or known (each obstacle on "
        "its own controller towards its goal, the goal in the domain; linear robots)",
    )
    parser.add_argument("--certify-depth", type=int, default=40,
                        help="splits of a box at most (default 40)")  # fmt: skip
    parser.add_argument("--certify-boxes", type=int, default=1_000_000,
                        help="boxes explored per condition at most (default 1e6)")  # fmt: skip
    parser.add_argument(
        "--certify-margin",
        type=finite_float,
        default=0.1,
        help="the domain: the demonstrations' relative states' box, widened on each side by "
        "this share of its width (default 0.1)",
    )
    parser.add_argument(
        "--certify-out",
        type=Path,
        default=None,
        help="where the certificate goes (default: BARRIER.certificate.json beside --barrier, "
        "else certificate-ENV.json)",
    )


def _run(args) -> int:
    check_choice(args.env, ENV_NAMES, "env")
    check_policy(args.policy, args.env)
    if args.episodes < 1 or args.starts < 1 or args.seed < 0:
        raise UsageError("--episodes and --starts must be positive, --seed non-negative")
    if args.alpha <= 0:
        raise UsageError(f"--filter.alpha must be positive, got {args.alpha}")
    if args.certify_depth < 1 or args.certify_boxes < 1 or args.certify_margin < 0:
        raise UsageError("--certify-depth and --certify-boxes must be positive, "
                         "--certify-margin non-negative")  # fmt: skip
    check_episodes(args.env, args.episodes, steps=make_env(args.env).horizon)
    writable_cache()
    torch.set_num_threads(1)
    data = load_or_generate(DataConfig(env=args.env))
    if args.barrier is None:
        barrier = barrier_of_env(args.env, data)
    else:
        barrier, _ = load_barrier(args.barrier, env=args.env)
    if not barrier.has_casadi_form:
        raise UsageError(f"--barrier: a {type(barrier).__name__} has no CasADi form, which the "
                         "inspection's symbolic Lie derivatives need")  # fmt: skip
    if args.certify:  # refused before any work
        dyn = pair_dynamics(make_env(args.env).system, barrier, data, args.certify_margin,
                            known=args.certify_model == "known")  # fmt: skip
    report = inspect_barrier(args, data, barrier.double())
    if args.certify:
        report["certificate"] = certificate(args, data, barrier.double(), dyn)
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
    for name, c in report.get("certificate", {}).get("conditions", {}).items():
        if c["verdict"] != "certified":
            failed.append(f"certificate: {name} ({MEANINGS[name]}) {c['verdict']}")
    return failed


def rollout_r3(
    env_name: str, barrier: Barrier, policy: str, episodes: int, alpha: float, seed: int
) -> dict:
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


def inspect_barrier(args, data, barrier: Barrier) -> dict:
    """The report: dynamics, dependencies, conditions, their rates, the worst pair found."""
    system = make_env(args.env).system
    report: dict = {"env": args.env, "alpha": args.alpha, "dynamics": dynamics_text(system)}
    report["depends_on"] = dependencies(system, barrier)
    report["conditions"] = {
        "R1": "h(x) >= 0 for x in S_s (demonstration states)",
        "R2'": "h(x) < 0 for x in S_pd (potentially dangerous states)",
        "R3": f"(h(T(x, pi(x))) - h(x)) / {system.dt} + {args.alpha} h(x) >= 0 where h(x) >= 0",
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
    h, lfh, lgh = evaluate_batch(lie_derivatives(system, barrier), safe.numpy())
    m = admissible_margin(h, lfh, lgh, system.robot.u_max, args.alpha)
    m_near = m[np.arange(len(m)), h.argmin(1)]
    report["heldout"]["r3_admissible_rate"] = float((m_near >= 0).mean())
    report["rollouts"] = rollout_r3(
        args.env, barrier, args.policy, args.episodes, args.alpha, args.seed
    )
    starts, box = search_starts(system, barrier, torch.cat([safe, danger]), args.starts, args.seed)

    def bar(starts):
        return progress_bar(
            starts, desc="counterexample search", enabled=not args.quiet, leave=False
        )

    report["counterexample_search"] = search_counterexamples(
        system, barrier, starts, box, args.alpha, progress=bar
    )
    return report


def certificate(args, data, barrier: Barrier, dyn: PairDynamics) -> dict:
    """The certificate of R1 and R3 (:func:`solvers.certify.certify`), and where it went."""
    system = make_env(args.env).system
    a_max = FilterConfig.obstacle_acceleration if args.certify_model == "bounded" else 0.0
    config = CertifyConfig(alpha=args.alpha, obstacle_acceleration=a_max,
                           known=args.certify_model == "known", margin=args.certify_margin,
                           depth=args.certify_depth, boxes=args.certify_boxes)  # fmt: skip
    bars = {}

    def progress(condition):  # one bar per condition, the previous one closed
        for bar in bars.values():
            bar.close()
        bars[condition] = progress_bar(total=config.boxes, desc=f"certify {condition}",
                                       unit="box", enabled=not args.quiet, leave=False)  # fmt: skip
        return lambda explored, _open, bar=bars[condition]: bar.update(explored - bar.n)

    conditions = barrier_certificate(system, data, barrier, config, progress=progress, dyn=dyn)
    for bar in bars.values():
        bar.close()
    with torch.no_grad():
        safe = float((barrier.h(data.safe_heldout.double()) >= 0).float().mean())
    sets = {"safe": data.safe, "safe_heldout": data.safe_heldout, "dangerous": data.dangerous}
    doomed = {k: [doomed_states(system, dyn, x), len(x)] for k, x in sets.items()}
    full = {
        "env": args.env, "alpha": args.alpha, "obstacle_model": args.certify_model,
        "obstacle_acceleration": a_max, "coordinates": pair_coordinates(system, dyn),
        "safe_set_share": safe, "conditions": {c: summary(r) for c, r in conditions.items()},
        "doomed_states": None if doomed["safe"][0] is None else doomed,
    }  # fmt: skip
    out = args.certify_out or (
        args.barrier.with_suffix(".certificate.json") if args.barrier is not None
        else Path(f"certificate-{args.env}.json")
    )  # fmt: skip
    boxes = out.with_suffix(".boxes.npz")
    full["boxes_file"] = boxes.name
    full["boxes_layout"] = "CONDITION.KIND.lo / .hi: float64 [K, len(q) + len(r)] in w = (q, r) "
    full["boxes_layout"] += "(KIND: certified, refuted, undecided)"
    write_atomic(boxes, lambda f: save_boxes(f, conditions))
    write_text_atomic(out, json.dumps(full, indent=1) + "\n")
    keys = ("verdict", "certified_share", "refuted_share", "undecided_share",
            "boxes_explored", "seconds")  # fmt: skip
    report = {k: v for k, v in full.items() if k != "conditions"}
    report["conditions"] = {c: {k: r[k] for k in keys} for c, r in conditions.items()}
    report["file"] = str(out)
    report["text"] = [share_text(r) for r in conditions.values()]
    return report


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
    else:
        verdict = "COUNTEREXAMPLE to R3" if cs["found"] else "no counterexample"
        print(
            f"counterexample search ({cs['starts']} starts): {verdict}; worst margin "
            f"{cs['worst_margin']:.4f} at h = {cs['worst_h']:.4f}"
        )
        print(f"  agent    {np.round(cs['worst_pair']['agent'], 4).tolist()}")
        print(f"  obstacle {np.round(cs['worst_pair']['obstacle'], 4).tolist()}")
    if "certificate" in report:
        c = report["certificate"]
        print(f"certificate ({c['obstacle_model']} obstacles, alpha {c['alpha']}; safe set: "
              f"{c['safe_set_share']:.2%} of held-out safe states) -> {c['file']}")  # fmt: skip
        for line in c["text"]:
            print(f"  {line}")
        if c.get("doomed_states"):
            counts = ", ".join(f"{k} {n} of {t}" for k, (n, t) in c["doomed_states"].items())
            print(f"  states with a pair that collides whatever the input: {counts}")


if __name__ == "__main__":
    sys.exit(main())
