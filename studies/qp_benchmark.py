"""QP safety-filter benchmark: every configuration on the same states from real rollouts.

States come from rollouts of ``--episodes`` episodes of a policy (the nominal LQR by
default, the policy the filter most often corrects; with ``--policy RUN --filtered``,
an AIRL run behind the study's filter: the states of a study evaluation), filtered one
time step at a time (a batch of B = episodes
states, in episode order, so that OSQP warm-starts each episode from its previous
step). A configuration is a QP backend and a way of computing the Lie derivatives: every
backend with CasADi's, and the batch backends with torch autograd's as well. Per
configuration: the median time per filtered state, split into Lie-derivative evaluation,
QP build and solve, its speed-up over the cvxpy path in the same run, the largest
deviation from the cvxpy reference and the share of states within 1e-5 of it, and the
infeasible share. Written to ``--out`` (CSV) and ``--table`` (LaTeX, booktabs).

    python -m studies.qp_benchmark --env racecar-16 --barrier PATH
    python -m studies.qp_benchmark --episodes 1024 --steps 10    # B = 1024, 10 time steps
    python -m studies.qp_benchmark --env drone-32 --barrier B --policy AIRL_RUN --filtered
"""

from __future__ import annotations

import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from cbfirl.barrier import Barrier, barrier_of_env, load_barrier
from cbfirl.cli import (
    Parser,
    check_choice,
    count_arg,
    guarded,
    seed_arg,
    writable_cache,
    writable_folder,
)
from cbfirl.data import DataConfig, load_or_generate
from cbfirl.envs import ENV_NAMES, make_env
from cbfirl.io import default_cache_dir, write_csv_atomic, write_text_atomic
from cbfirl.policies import check_policy, policy_factory
from cbfirl.rollout import check_episodes, initial_states, rollout
from solvers.config import UsageError
from solvers.qp import available_backends, batch_backends
from solvers.qp_filter import FilterConfig, SafetyFilter
from solvers.symbolic import (
    compiler_available,
    evaluate_batch,
    lie_derivatives,
    pairs_lie_function,
)
from studies.tables import Section, tabular

REFERENCE = "cvxpy"
"""The reference configuration: cvxpy, CasADi's Lie derivatives."""


def configurations(backends: list[str]) -> dict[str, tuple[str, str]]:
    """Name -> (backend, Lie derivatives) for the backends to time."""
    out = {b: (b, "casadi") for b in backends}
    out |= {f"{b} + torch": (b, "torch") for b in backends if b in batch_backends()}
    return out


def rollout_states(
    env_name: str, episodes: int, seed: int, policy: str, barrier: Barrier | None
) -> tuple[np.ndarray, np.ndarray]:
    """States [T, E, nx] that ``policy`` visits and its own inputs there [T, E, nu].

    With a ``barrier`` the policy runs behind the study's filter on it; its own inputs
    are what the filter gets as u_ref.
    """
    env = make_env(env_name, num_envs=episodes)
    x0 = initial_states(env_name, episodes, seed)
    r = rollout(env, policy_factory(policy, barrier=barrier)(env), x0, record=True)
    states = r.states[:-1]
    reference = policy_factory(policy)(env)
    u_ref = torch.stack([reference(x) for x in states])
    return states.double().numpy(), u_ref.double().numpy()


def benchmark(
    filters: dict[str, SafetyFilter], states: np.ndarray, u_ref: np.ndarray, progress: bool
):
    """Filter every state with every backend, interleaved step by step.

    Interleaving puts every backend under the same load of this shared machine, so
    their medians compare. Returns inputs [T, E, nu] and timings per backend.
    """
    t_steps, episodes = states.shape[:2]
    u = {name: np.empty_like(u_ref) for name in filters}
    times = {name: {"lie": [], "build": [], "solve": [], "infeasible": []} for name in filters}
    for t in tqdm(range(t_steps), desc="steps", disable=not progress, leave=False):
        for name, flt in filters.items():
            u[name][t], info = flt(states[t], u_ref[t])
            rec = times[name]
            rec["lie"].append(info["lie_s"] / episodes)
            rec["build"].append(info["build_s"] / episodes)
            rec["solve"].append(info["solve_s"] / episodes)
            rec["infeasible"].append(float((~info["feasible"]).mean()))
    summary = {
        name: {
            "lie_us": 1e6 * statistics.median(r["lie"]),
            "build_us": 1e6 * statistics.median(r["build"]),
            "solve_us": 1e6 * statistics.median(r["solve"]),
            "infeasible": float(np.mean(r["infeasible"])),
        }
        for name, r in times.items()
    }
    return u, summary


def lie_variants(system, barrier, states: np.ndarray, max_constraints: int) -> list[dict]:
    """Median us per state of every form of the Lie derivatives.

    Per state (mapped or full) or one evaluation over the batch's pairs, in CasADi's
    virtual machine or compiled C, or by torch autograd.
    """
    steps = states[:: max(1, states.shape[0] // 20)]
    forms = {}
    for compiled in (False, True) if compiler_available() else (False,):
        tag = "C" if compiled else "VM"
        for method in ("mapped", "full"):
            fn = lie_derivatives(
                system, barrier, method=method, compiled=compiled, cache_dir=default_cache_dir()
            )
            forms[f"{method} per state ({tag}), all {system.num_obstacles}"] = lambda x, fn=fn: (
                evaluate_batch(fn, x)
            )
        flt = SafetyFilter(
            system,
            barrier,
            max_constraints=max_constraints,
            lie_derivatives="casadi",
            compiled=compiled,
            cache_dir=default_cache_dir(),
        )
        forms[f"filter, batched ({tag}), nearest {flt.m}"] = flt.lie_derivatives
    flt = SafetyFilter(system, barrier, max_constraints=max_constraints)
    per_state = pairs_lie_function(system, barrier, flt.m)
    forms[f"filter, pairs mapped per state (VM), nearest {flt.m}"] = lambda x: _mapped_pairs(
        per_state, flt, x
    )
    torch_filter = SafetyFilter(
        system, barrier, max_constraints=max_constraints, lie_derivatives="torch"
    )
    forms[f"filter, torch autograd, nearest {flt.m}"] = torch_filter.lie_derivatives
    times = {name: [] for name in forms}
    for x in steps:  # interleaved, as for the backends
        for name, fn in forms.items():
            t0 = time.perf_counter()
            fn(x)
            times[name].append((time.perf_counter() - t0) / x.shape[0])
    return [{"form": k, "us_per_state": 1e6 * statistics.median(v)} for k, v in times.items()]


def _mapped_pairs(fn, flt: SafetyFilter, x: np.ndarray):
    """The filter's Lie derivatives as they were first computed.

    One function of a state's M pairs, mapped over the batch (evaluated once per state).
    """
    za, zo = flt.nearest_pairs(x)
    nb = zo.shape[2]
    return fn.map(x.shape[0])(za.reshape(-1, nb).T, zo.reshape(-1, nb).T)


def write_table(rows: list[dict], path: Path, env: str, states: int) -> None:
    """The benchmark as a booktabs tabular (paper/main.tex floats it), the fastest in bold."""
    best = min(r["total_us"] for r in rows)
    cells = []
    for r in rows:
        total = f"{r['total_us']:.1f}"
        if r["total_us"] == best:
            total = f"\\textbf{{{total}}}"
        name = r["backend"].replace("_", "\\_")
        cells.append([
            f"\\texttt{{{name}}}", f"{r['lie_us']:.1f}", f"{r['build_us']:.1f}",
            f"{r['solve_us']:.1f}", total, f"{r['speedup']:.0f}$\\times$", f"{r['max_dev']:.1e}",
            f"{r['infeasible']:.3f}",
        ])  # fmt: skip
    head = ["Configuration", *(f"{part} ($\\mu$s)" for part in ("Lie", "Build", "Solve", "Total")),
            "vs cvxpy", "Max $|u - u_{\\mathrm{cvxpy}}|$", "Infeasible"]  # fmt: skip
    caption = (
        f"% QP safety filter on {env}: median time per filtered state over {states} "
        "rollout states, one thread; vs cvxpy: speed-up over the cvxpy path in the same run. "
        "Generated by python -m studies.qp_benchmark.\n"
    )
    write_text_atomic(path, caption + tabular("lrrrrrrr", [head], [Section(cells)]) + "\n")


def _add_state_arguments(parser: Parser) -> None:
    """The flags of the states the filter is timed on: env, barrier, rollouts."""
    parser.add_argument("--env", default="racecar-16", help="environment (default racecar-16)")
    parser.add_argument(
        "--barrier",
        type=Path,
        default=None,
        help="barrier checkpoint (default: train one on the cached data)",
    )
    parser.add_argument(
        "--episodes",
        type=int,
        default=100,
        help="rollout episodes; states = episodes x horizon (default 100)",
    )
    parser.add_argument(
        "--policy",
        default="nominal",
        help="policy whose rollouts give the states: nominal (default), expert or a "
        "training run (PATH); its inputs are the filter's u_ref",
    )
    parser.add_argument(
        "--filtered",
        action="store_true",
        help="roll the policy out behind the study's filter (FilterConfig's defaults), so "
        "that the states are those of a study evaluation (AIRL + QP with --policy RUN)",
    )
    parser.add_argument(
        "--steps",
        type=int,
        default=None,
        help="time only the first STEPS time steps of the rollouts (default: all)",
    )
    parser.add_argument("--seed", type=seed_arg, default=0, help="evaluation seed of the rollouts")


def main(argv: list[str] | None = None) -> int:
    """Command-line entry point."""
    parser = Parser(
        prog="python -m studies.qp_benchmark",
        description="Time every configuration (QP backend, Lie derivatives) of the safety "
        "filter on states from real rollouts and check each against the cvxpy reference.",
    )
    _add_state_arguments(parser)
    parser.add_argument(
        "--backends", nargs="+", default=None, help="backends to time (default: all installed)"
    )
    parser.add_argument(
        "--max-constraints",
        type=count_arg,
        default=FilterConfig.max_constraints,
        help=f"nearest obstacles with a CBF row (default {FilterConfig.max_constraints})",
    )
    parser.add_argument(
        "--out",
        type=Path,
        default=Path("results/qp_benchmark.csv"),
        help="CSV output (default results/qp_benchmark.csv)",
    )
    parser.add_argument(
        "--table",
        type=Path,
        default=Path("paper/tables/qp_benchmark.tex"),
        help="LaTeX output (default paper/tables/qp_benchmark.tex)",
    )
    parser.add_argument("--quiet", action="store_true", help="no progress report on stderr")
    args = parser.parse_args(argv)
    return guarded(lambda: _run(args))


def _run(args) -> int:
    check_choice(args.env, ENV_NAMES, "env")
    check_policy(args.policy, args.env)
    installed = available_backends()
    backends = args.backends or installed
    unknown = [b for b in backends if b not in installed]
    if unknown:
        raise UsageError(f"unknown QP backend {unknown[0]!r}; installed: {', '.join(installed)}")
    if args.episodes < 1 or (args.steps is not None and args.steps < 1):
        raise UsageError("--episodes and --steps must be positive")
    check_episodes(args.env, args.episodes, steps=make_env(args.env).horizon)
    for path, what in ((args.out, "--out"), (args.table, "--table")):
        writable_folder(path.parent, f"{what}'s folder")
    writable_cache()
    if REFERENCE not in backends:
        backends = [REFERENCE, *backends]
    torch.set_num_threads(1)
    if args.barrier is None:
        barrier = barrier_of_env(args.env, load_or_generate(DataConfig(env=args.env)))
    else:
        barrier, _ = load_barrier(args.barrier, env=args.env)
    barrier = barrier.double()
    system = make_env(args.env).system
    states, u_ref = rollout_states(
        args.env, args.episodes, args.seed, args.policy, barrier if args.filtered else None
    )
    states, u_ref = states[: args.steps], u_ref[: args.steps]
    progress = not args.quiet
    filters = {
        name: SafetyFilter(
            system,
            barrier,
            backend=backend,
            lie_derivatives=lie,
            max_constraints=args.max_constraints,
        )
        for name, (backend, lie) in configurations(backends).items()
    }
    results, timing = benchmark(filters, states, u_ref, progress)
    rows = [{"backend": name, **timing[name]} for name in filters]
    ref = results[REFERENCE]
    for row in rows:
        dev = np.abs(results[row["backend"]] - ref).max(-1)
        row["max_dev"] = float(dev.max())
        row["within_1e-5"] = float((dev <= 1e-5).mean())
        row["total_us"] = row["lie_us"] + row["build_us"] + row["solve_us"]
    reference_us = next(r["total_us"] for r in rows if r["backend"] == REFERENCE)
    for row in rows:
        row["speedup"] = reference_us / row["total_us"]
    rows.sort(key=lambda r: r["total_us"])
    lie_rows = lie_variants(system, barrier, states, args.max_constraints)
    n_states = states.shape[0] * states.shape[1]
    write_csv_atomic(args.out, rows)
    write_table(rows, args.table, args.env, n_states)
    print_rows(rows, lie_rows, f"{args.env}: {n_states} rollout states")
    return 0


def print_rows(rows: list[dict], lie_rows: list[dict], title: str) -> None:
    """The benchmark as plain text."""
    print(f"{title}, median us per filtered state")
    print(
        f"{'configuration':30s} {'lie':>7s} {'build':>7s} {'solve':>8s} {'total':>8s} "
        f"{'vs cvxpy':>8s} {'max dev':>9s} {'<=1e-5':>7s} {'infeas.':>7s}"
    )
    for r in rows:
        print(
            f"{r['backend']:30s} {r['lie_us']:7.1f} {r['build_us']:7.1f} {r['solve_us']:8.1f} "
            f"{r['total_us']:8.1f} {r['speedup']:7.0f}x {r['max_dev']:9.1e} "
            f"{r['within_1e-5']:7.4f} {r['infeasible']:7.4f}"
        )
    print("Lie derivatives, median us per state:")
    for r in lie_rows:
        print(f"  {r['form']:52s} {r['us_per_state']:8.1f}")


if __name__ == "__main__":
    sys.exit(main())
