r"""The mathematics of inspecting a pair barrier's CBF conditions, symbolically.

Of a full system and a pair barrier (:mod:`solvers.protocols`): the robot's f(x) and g(x)
as CasADi prints them, the state components that L_f h and L_g h of one agent-obstacle
pair depend on, and a search for counterexamples to the continuous-time condition, a pair
with h >= 0 where no admissible input satisfies it,

    m(z) = L_f h(z) + max_{|u_j| <= u_max_j} L_g h(z) u + alpha h(z)
         = L_f h(z) + sum_j u_max_j |L_g h_j(z)| + alpha h(z) < 0,

minimising m with ipopt (CasADi nlpsol) from many starts inside a box of pairs. The
command that reports them on a trained barrier, with its rates on data and rollouts, is
``python -m cbfirl.inspect``.
"""

from __future__ import annotations

import sys
from collections.abc import Callable, Iterable

import casadi as ca
import numpy as np
import torch

from solvers.protocols import PairBarrier, PairSystem
from solvers.symbolic import pairs_lie_function


def body_symbols(system: PairSystem, prefix: str) -> ca.SX:
    """Named symbols of one body: its robot state then its goal position."""
    robot = system.robot
    goal = [f"goal_{a}" for a in "xyz"[: robot.dim]]
    return ca.vertcat(*[ca.SX.sym(f"{prefix}{n}") for n in (*robot.state_names, *goal)])


def dynamics_text(system: PairSystem) -> dict[str, str]:
    """f and g of the agent and an obstacle's drift, as CasADi prints them.

    From the body-level CasADi forms of the system (the robot's one definition), so that
    nonlinear terms (sin theta, ...) print as they are.
    """
    za, zo = body_symbols(system, "a."), body_symbols(system, "o.")
    n = system.robot.n
    g = system.g_casadi(ca.vertcat(za, ca.SX.zeros(system.nx - system.body_dim)))
    return {
        "agent_f": str(ca.simplify(system.agent_drift_casadi(za))[:n]),
        "agent_g": str(ca.simplify(g[:n, :])),
        "obstacle_f": str(ca.simplify(system.obstacle_drift_casadi(zo))[:n]),
    }


def pair_margin_expressions(system: PairSystem, barrier: PairBarrier):
    """Symbols z = [z_agent; z_obstacle] and one pair's h, L_f h and L_g h [1, nu] of z."""
    nb = system.body_dim
    z = ca.MX.sym("z", 2 * nb)
    h, lfh, lgh = pairs_lie_function(system, barrier, 1)(z[:nb], z[nb:])
    return z, h, lfh, lgh.T


def dependencies(system: PairSystem, barrier: PairBarrier) -> dict[str, list[str]]:
    """State components that L_f h and L_g h of one pair structurally depend on."""
    z, _, lfh, lgh = pair_margin_expressions(system, barrier)
    za, zo = body_symbols(system, "agent."), body_symbols(system, "obstacle.")
    names = [str(s) for s in ca.vertsplit(ca.vertcat(za, zo))]

    def used(expr):
        cols = sorted(set(ca.jacobian(expr, z).sparsity().get_col()))
        return [names[c] for c in cols]

    return {"Lfh": used(lfh), "Lgh": used(ca.vec(lgh))}


def admissible_margin(
    h: np.ndarray, lfh: np.ndarray, lgh: np.ndarray, u_max: np.ndarray, alpha: float
) -> np.ndarray:
    """m = L_f h + sum_j u_max_j |L_g h_j| + alpha h of h, L_f h [...] and L_g h [..., nu]."""
    return lfh + np.abs(lgh) @ u_max + alpha * h


def objective_at(z, h, lfh, lgh, u_max, alpha):
    """The exact best admissible margin m (with |L_g h|, for evaluation, not for ipopt)."""
    return lfh + ca.dot(u_max, ca.fabs(lgh.T)) + alpha * h


def search_counterexamples(
    system: PairSystem,
    barrier: PairBarrier,
    starts: np.ndarray,
    box: tuple[np.ndarray, np.ndarray],
    alpha: float,
    *,
    progress: Callable[[Iterable], Iterable] = iter,
) -> dict:
    """Minimise the best admissible margin m over pairs with h >= 0 (ipopt, many starts).

    max over the input box of L_g h u is sum_j u_max_j |L_g h_j|, written smoothly with
    t_j >= +-L_g h_j (so the NLP is smooth). ``progress`` wraps the starts' iteration (a
    progress bar).
    """
    nb, nu = system.body_dim, system.nu
    z, h, lfh, lgh = pair_margin_expressions(system, barrier)
    t = ca.MX.sym("t", nu)
    u_max = ca.DM(system.robot.u_max)
    objective = lfh + ca.dot(u_max, t) + alpha * h
    g = ca.vertcat(h, t - lgh.T, t + lgh.T)
    options = {"ipopt.print_level": 0, "print_time": 0, "ipopt.sb": "yes",
               "ipopt.hessian_approximation": "limited-memory", "ipopt.max_iter": 300}  # fmt: skip
    solver = ca.nlpsol("r3_counterexample", "ipopt", {"x": ca.vertcat(z, t), "f": objective,
                       "g": g}, options)  # fmt: skip
    lo, hi = box
    lbx, ubx = np.r_[lo, np.zeros(nu)], np.r_[hi, np.full(nu, np.inf)]
    evaluate = ca.Function("margin", [z], [objective_at(z, h, lfh, lgh, u_max, alpha), h])
    gradient = ca.Function("lgh", [z], [lgh])
    best = None
    for z0 in progress(starts):
        t0 = np.abs(np.asarray(gradient(z0)).ravel())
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


def search_starts(
    system: PairSystem, barrier: PairBarrier, states: torch.Tensor, n: int, seed: int
) -> tuple[np.ndarray, tuple[np.ndarray, np.ndarray]]:
    """``n`` starts of the search, and its box: the nearest pairs of ``states``, padded 10%."""
    nb = system.body_dim
    pool = states.numpy()
    zb = pool.reshape(len(pool), system.num_bodies, nb)
    with torch.no_grad():
        near = barrier(states).argmin(1).numpy()
    pairs = np.concatenate([zb[:, 0], zb[np.arange(len(pool)), near + 1]], axis=1)
    lo, hi = pairs.min(0), pairs.max(0)
    pad = 0.1 * (hi - lo) + 1e-6
    rng = np.random.default_rng(seed)
    return pairs[rng.choice(len(pairs), size=n, replace=False)], (lo - pad, hi + pad)


if __name__ == "__main__":  # the command moved up, beside the toolkit's other commands
    print(
        "error: the inspection's command is python -m cbfirl.inspect (same flags)", file=sys.stderr
    )
    sys.exit(2)
