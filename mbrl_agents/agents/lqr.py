"""LQR on a learned linear model: fit ``x' = A x + B u + c``, solve the Riccati equation, act.

The cost ``-r(x, u)`` is expanded to second order at ``(x, u) = (0, 0)`` (exact for a quadratic
reward such as ``mbrl/LinearQuadratic-v0``'s) into the affine LQR form
``x'Qx + u'Ru + 2x'Nu + 2q'x + 2r'u``: ``Q = l_xx / 2``, ``R = l_uu / 2``, ``N = l_ux' / 2``,
``q = l_x / 2``, ``r = l_u / 2``.

- ``mode="finite"`` (the default when the env's episode length ``T`` is known): time-varying
  gains of the ``T``-step problem, ``u_t = K_t x + k_t`` with ``t`` the step in the episode.
- ``mode="infinite"``: the stationary gain from the DARE (scipy) and the stationary affine term
  from ``(I - (A + BK)') p = q + K'r + (A + BK)' P c``, ``k = -(R + B'PB)^-1 (r + B'(Pc + p))``
  (the ``t -> -inf`` limit of the finite-horizon law; checked against it in the tests).
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor

from mbrl_agents.agents.base import ModelBasedAlgorithm, PlannerPolicy, PlanningError
from mbrl_agents.control import quadratize
from mbrl_agents.control.lqr import finite_horizon_lqr, infinite_horizon_lqr
from mbrl_agents.models.linear import LinearModel

MODES = ("auto", "finite", "infinite")


def stationary_affine_lqr(A: Tensor, B: Tensor, c: Tensor, Q: Tensor, R: Tensor, N: Tensor, q: Tensor,
                          r: Tensor) -> tuple[Tensor, Tensor]:
    """The stationary law ``u = K x + k`` of the affine infinite-horizon LQR problem.

    Args:
        A: ``(n, n)``. B: ``(n, m)``. c: ``(n,)`` drift. Q: ``(n, n)``. R: ``(m, m)``.
        N: ``(n, m)`` cross cost. q: ``(n,)``, r: ``(m,)`` linear costs (the factor-2 convention).

    Returns:
        ``K (m, n)`` and ``k (m,)``.

    Raises:
        ValueError: if ``(A, B)`` is not stabilisable (from the DARE).
    """
    sol = infinite_horizon_lqr(A, B, Q, R, N)
    K, P = sol.K, sol.P
    n = A.shape[0]
    Acl = A + B @ K
    p = torch.linalg.solve(torch.eye(n, dtype=A.dtype) - Acl.T, q + K.T @ r + Acl.T @ (P @ c))
    Huu = R + B.T @ P @ B
    k = -torch.linalg.solve(Huu, r + B.T @ (P @ c + p))
    return K, k


class LQRPolicy(PlannerPolicy):
    """Linear model + (affine) LQR.

    Args (beyond :class:`PlannerPolicy`'s):
        mode: ``"auto"`` (finite when ``episode_steps`` is known), ``"finite"`` or ``"infinite"``.
        episode_steps: the env's episode length T (from its TimeLimit), or None.
        ridge: ridge weight of the least-squares fit.
        action_reg: added to ``R``'s diagonal (keeps it positive definite for rewards without
            an action cost).
    """

    def __init__(self, *args: Any, mode: str = "auto", episode_steps: int | None = None, ridge: float = 0.0,
                 action_reg: float = 1e-8, **kwargs: Any) -> None:
        if mode not in MODES:
            raise ValueError(f"unknown LQR mode {mode!r}; valid: {', '.join(MODES)}")
        if mode == "finite" and not episode_steps:
            raise ValueError("mode='finite' needs the episode length (an env with a TimeLimit)")
        self.mode = ("finite" if episode_steps else "infinite") if mode == "auto" else mode
        self.episode_steps = int(episode_steps) if episode_steps else None
        self.ridge, self.action_reg = float(ridge), float(action_reg)
        kwargs.setdefault("horizon", self.episode_steps or 1)
        super().__init__(*args, **kwargs)
        self.K: Tensor | None = None
        self.k: Tensor | None = None
        self._t: Tensor | None = None

    def _build_model(self) -> LinearModel:
        return LinearModel(ridge=self.ridge)

    @property
    def linear(self) -> LinearModel:
        """The fitted linear model (the world model's forward model)."""
        return self.model_as(LinearModel)

    def reset_planner(self) -> None:
        pass  # the step counters stay: a refit mid-episode keeps the time index

    def cost_terms(self) -> tuple[Tensor, ...]:
        """``(Q, R, N, q, r)`` of the cost's expansion at zero (float64)."""
        n, m = self.obs_dim, self.act_dim
        z = torch.zeros(1, n, dtype=torch.float64), torch.zeros(1, m, dtype=torch.float64)
        e = quadratize(lambda x, u: -self.reward(x, u), *z)
        Q, R = 0.5 * e.l_xx[0], 0.5 * e.l_uu[0] + self.action_reg * torch.eye(m, dtype=torch.float64)
        Q, R = 0.5 * (Q + Q.T), 0.5 * (R + R.T)
        return Q, R, 0.5 * e.l_ux[0].T, 0.5 * e.l_x[0], 0.5 * e.l_u[0]

    def _after_fit(self) -> None:
        """Solves the Riccati equation on the newly fitted linear model."""
        A, B, c = self.linear.A, self.linear.B, self.linear.c
        assert A is not None and B is not None and c is not None
        Q, R, N, q, r = self.cost_terms()
        try:
            if self.mode == "finite":
                assert self.episode_steps is not None
                sol = finite_horizon_lqr(A, B, Q, R, self.episode_steps, c=c, q=q, r=r, N=N)
                self.K, self.k = sol.K, sol.k
            else:
                K, k = stationary_affine_lqr(A, B, c, Q, R, N, q, r)
                self.K, self.k = K[None], k[None]
        except ValueError as err:
            raise PlanningError(f"LQR on the fitted linear model failed: {err}") from err

    def _plan(self, obs: Tensor, starts: Tensor) -> tuple[Tensor, dict[str, float]]:
        assert self.K is not None and self.k is not None
        B = obs.shape[0]
        if self._t is None or self._t.shape[0] != B:
            self._t = torch.zeros(B, dtype=torch.long)
        self._t[starts] = 0
        idx = self._t.clamp(max=self.K.shape[0] - 1)
        K, k = self.K[idx].to(obs), self.k[idx].to(obs)
        u = (K @ obs[..., None])[..., 0] + k
        self._t = self._t + 1
        return u, {"time_index": float(idx.float().mean())}

    def _planner_state(self) -> dict[str, Any]:
        return {"K": self.K, "k": self.k, "t": self._t}

    def _load_planner_state(self, state: dict[str, Any]) -> None:
        self.K, self.k, self._t = state["K"], state["k"], state["t"]


class LQR(ModelBasedAlgorithm):
    """LQR on a least-squares linear model (``--algo lqr``); exact on ``mbrl/LinearQuadratic-v0``.

    Args:
        env: env id, env or VecEnv (flat Box observations, Box actions).
        mode: ``"auto"`` (finite-horizon when the env's episode length is known), ``"finite"``
            or ``"infinite"``.
        ridge: ridge weight of the least-squares fit (0: plain least squares).
        learning_starts: uniform-random steps before the first fit.
        refit_every: refit every this many env steps.
        reward: learned-reward settings for envs without a known reward.
        buffer_size, tensorboard_log, verbose, device, seed: as in SB3.
        threads: torch threads inside ``learn`` / ``predict`` (``"auto"``: 1 on the CPU; None: leave
            torch's setting), restored afterwards.
    """

    policy_class_default = LQRPolicy

    def __init__(self, env: Any, mode: str = "auto", ridge: float = 0.0, learning_starts: int = 100,
                 refit_every: int = 50, reward: dict[str, Any] | None = None,
                 buffer_size: int = 1_000_000, tensorboard_log: str | None = None, verbose: int = 0,
                 device: torch.device | str = "auto", seed: int | None = None, policy: Any = None,
                 threads: int | str | None = "auto", _init_setup_model: bool = True) -> None:
        policy_kwargs = {"mode": mode, "ridge": float(ridge), "reward": dict(reward or {})}
        super().__init__(env, policy_kwargs=policy_kwargs, learning_starts=learning_starts,
                         refit_every=refit_every, buffer_size=buffer_size, tensorboard_log=tensorboard_log,
                         verbose=verbose, device=device, seed=seed, policy=policy, threads=threads,
                         _init_setup_model=False)
        if self.env is not None:
            spec = self.env.get_attr("spec", 0)[0]
            self.policy_kwargs["episode_steps"] = getattr(spec, "max_episode_steps", None)
        if _init_setup_model:
            self._setup_model()


__all__ = ["LQR", "LQRPolicy", "stationary_affine_lqr"]
