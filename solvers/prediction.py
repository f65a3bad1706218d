"""What the predictive filter predicts: the agent's path under a plan, the obstacles' paths.

Every obstacle's path is predicted by the obstacle model (:mod:`solvers.obstacles`) over
the horizon's N steps; the agent's predicted body is affine in the planned inputs
U = (u_0, ..., u_{N-1}) for a linear robot,

    z_k = Phi_k z_0 + Gamma_k U,

with constant Phi and Gamma built once, and so to first order about the plan for any
other robot (:meth:`Prediction.nonlinear_path`, Gamma = dz_k/dU along it). The barrier is
evaluated along both paths (:meth:`Prediction.barrier_along`), under the bounded model at
its worst case on the obstacles' tube. :class:`solvers.predictive_filter.PredictiveFilter`
plans on them.
"""

from __future__ import annotations

import copy

import casadi as ca
import numpy as np
import torch

from solvers.obstacles import ObstacleModel
from solvers.protocols import LinearPairSystem, PairBarrier, PairSystem
from solvers.symbolic import pairs_gradient_function


class Prediction:
    """The predictions of the agent's and the M nearest obstacles' bodies over N steps.

    Parameters
    ----------
    system, barrier
        The full system and the barrier (its weights as they are now, in float64).
    horizon
        N, the plan's steps.
    max_obstacles
        M, the nearest obstacles predicted.
    obstacles
        The obstacle model of their paths.
    gradients
        ``torch`` or ``casadi``: how the barrier's gradient along the paths is taken.
    """

    def __init__(
        self, system: PairSystem, barrier: PairBarrier, *, horizon: int, max_obstacles: int,
        obstacles: ObstacleModel, gradients: str,
    ) -> None:  # fmt: skip
        self.system, self.barrier, self.horizon, self.m = system, barrier, horizon, max_obstacles
        self.obstacles, self.gradients = obstacles, gradients
        # the tube's radii at steps 0..N of the plan (zero but for the bounded model)
        self.tube = obstacles.tube(system.dt * np.arange(horizon + 1))
        # the weights as they are now, in double precision (as the CasADi embedding)
        self.barrier64 = copy.deepcopy(barrier).double().eval()
        self._gradients: dict[int, ca.Function] = {}
        # a linear robot's path is affine in the plan with constant coefficients, built
        # once here; any other robot's is linearised along each plan (nonlinear_path)
        self.linear = isinstance(system, LinearPairSystem)
        if self.linear:
            self._linear_model()

    def _linear_model(self) -> None:
        """Phi [N + 1, nb, nb] and Gamma [N + 1, nb, N nu] of a linear robot (module docstring)."""
        system, n = self.system, self.horizon
        nu, nb = system.nu, system.body_dim
        # agent: z_{k+1} = A z_k + B u_k (the full system's Euler step); obstacles: Ao
        a = self._agent_a = np.eye(nb) + system.dt * system.F_agent
        b = self._agent_b = system.dt * system.G_agent
        self._obstacle_step = np.eye(nb) + system.dt * system.F_obstacle
        powers = [np.linalg.matrix_power(a, k) for k in range(n + 1)]
        self.phi = np.stack(powers)
        self.gamma = np.zeros((n + 1, nb, n * nu))  # dz_k / dU
        for k in range(1, n + 1):
            for j in range(k):
                self.gamma[k, :, j * nu : (j + 1) * nu] = powers[k - 1 - j] @ b

    def paths(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The agent's body now [B, nb] and the M nearest obstacles' paths [B, N + 1, M, nb]."""
        system, b = self.system, x.shape[0]
        z = x.reshape(b, system.num_bodies, system.body_dim)
        pos = system.robot.pos
        d2 = ((z[:, 1:, pos] - z[:, :1, pos]) ** 2).sum(-1)
        near = np.argsort(d2, axis=1, kind="stable")[:, : self.m]
        obstacles = np.take_along_axis(z[:, 1:], near[..., None], 1)  # [B, M, nb]
        if not self.linear or not self.obstacles.uses_goal:  # the model's drift, stepped
            start = torch.from_numpy(np.ascontiguousarray(obstacles))
            path = self.obstacles.paths(system, start, self.horizon)
            return z[:, 0], path.movedim(0, 1).numpy()
        path = [obstacles]
        for _ in range(self.horizon):
            path.append(path[-1] @ self._obstacle_step.T)
        return z[:, 0], np.stack(path, axis=1)

    def agent_path(self, z0: np.ndarray, plan: np.ndarray) -> np.ndarray:
        """The agent's predicted bodies [B, N + 1, nb] under inputs ``plan`` [B, N * nu]."""
        if not self.linear:
            return self.nonlinear_path(z0, plan, jacobian=False)[0]
        return np.einsum("kij,bj->bki", self.phi, z0) + np.einsum("kiu,bu->bki", self.gamma, plan)

    def step(self, z: np.ndarray, u: np.ndarray) -> np.ndarray:
        """The agent's bodies [B, nb] one Euler step on under inputs u [B, nu]."""
        if not self.linear:
            with torch.no_grad():
                return self._agent_step(torch.from_numpy(z), torch.from_numpy(u)).numpy()
        return z @ self._agent_a.T + u @ self._agent_b.T

    # ---- a nonlinear robot: its path and Gamma along a plan (torch, double precision) ---
    def _agent_step(self, z: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """The agent body's Euler step z + dt (f(z) + g(z) u), as the full system steps it."""
        return z + self.system.dt * self.system.agent_rate(z, u)

    def _step_jacobian(self, z: torch.Tensor, u: torch.Tensor) -> np.ndarray:
        """dz_{k+1} / dz_k [B, nb, nb] of the agent's step at bodies z [B, nb], inputs u.

        One backward pass: the batch copied once per output, each copy's output summed.
        """
        nb = z.shape[-1]
        with torch.enable_grad():
            zr = z.detach().expand(nb, *z.shape).clone().requires_grad_(True)
            out = self._agent_step(zr, u.expand(nb, *u.shape))
            rows = torch.autograd.grad(torch.diagonal(out, dim1=0, dim2=2).sum(), zr)[0]
        return rows.transpose(0, 1).numpy()

    def nonlinear_path(self, z0: np.ndarray, plan: np.ndarray, *, jacobian: bool):
        """The agent's bodies [B, N + 1, nb] under ``plan`` [B, N nu], and Gamma.

        Gamma [B, N + 1, nb, N nu] = dz_k / dU along the path (None without
        ``jacobian``), chained as Gamma_{k+1} = A_k Gamma_k + [0 .. dt g(z_k) .. 0].
        """
        n, nu, dt = self.horizon, self.system.nu, self.system.dt
        b, nb = z0.shape
        z = torch.from_numpy(np.ascontiguousarray(z0))
        u = torch.from_numpy(np.ascontiguousarray(plan)).reshape(b, n, nu)
        path, gamma = [z], np.zeros((b, n + 1, nb, n * nu)) if jacobian else None
        with torch.no_grad():
            for k in range(n):
                if jacobian:
                    gamma[:, k + 1] = self._step_jacobian(z, u[:, k]) @ gamma[:, k]
                    gamma[:, k + 1, :, k * nu : (k + 1) * nu] = dt * self.system.agent_input(z)
                z = self._agent_step(z, u[:, k])
                path.append(z)
        return torch.stack(path, dim=1).numpy(), gamma

    def towards(self, z: np.ndarray, waypoint: np.ndarray) -> np.ndarray:
        """The robot's nominal input [B, nu] at bodies z towards ``waypoint`` [B, dim]."""
        robot = self.system.robot
        if self.linear:
            u = -(z[:, : robot.n] - waypoint @ robot.P.T) @ robot.K.T
        else:
            s, w = torch.from_numpy(z[:, : robot.n]), torch.from_numpy(waypoint)
            u = robot.controller_torch(s, w).numpy()
        return np.clip(u, -robot.u_max, robot.u_max)

    def barrier_along(
        self, agent: np.ndarray, obstacles: np.ndarray, *, gradient: bool = True, first: int = 0
    ):
        """h [B, K, M] along the paths and dh/dz_agent [B, K, M, nb], at steps first.. of the plan.

        The gradient is None without ``gradient``: the checks of a plan need h alone.
        Under the bounded obstacle model h is its worst case on the tube of radii r_k, w_k
        about each obstacle's path, to first order in them,

            h_k - r_k |dh/dp_o| - w_k |dh/dv_o|,

        and the gradient is h's own (the SQP linearises the margin as a constant; the
        acceptance of a plan checks the worst case itself).
        """
        b, k1, m, nb = obstacles.shape
        za = np.broadcast_to(agent[:, :, None], obstacles.shape).reshape(-1, nb)
        zo = obstacles.reshape(-1, nb)
        if self.gradients == "torch":
            z = torch.tensor(za, requires_grad=gradient)
            with torch.set_grad_enabled(gradient):
                h = self.barrier64.pairs(z, torch.from_numpy(zo))
            grad = torch.autograd.grad(h.sum(), z)[0].numpy() if gradient else None
            h = h.detach().numpy()
        else:
            pairs = za.shape[0]
            if pairs not in self._gradients:
                self._gradients[pairs] = pairs_gradient_function(self.barrier, nb, pairs)
            h, grad = self._gradients[pairs](za.T, zo.T)
            h, grad = np.asarray(h), (np.asarray(grad).T if gradient else None)
        h = h.reshape(b, k1, m)
        if self.obstacles.robust:
            dp, dv = self.barrier64.obstacle_gradients(torch.from_numpy(za), torch.from_numpy(zo))
            r, w = (radius[first : first + k1, None] for radius in self.tube)
            h = h - r * dp.norm(dim=-1).numpy().reshape(b, k1, m)
            h = h - w * dv.norm(dim=-1).numpy().reshape(b, k1, m)
        return h, None if grad is None else grad.reshape(b, k1, m, nb)
