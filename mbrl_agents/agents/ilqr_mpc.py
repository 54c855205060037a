"""iLQR-MPC on a learned model's mean, acting through the plan's tube between re-plans.

Every ``replan_every`` steps, iLQR (box-DDP, warm-started with the shifted previous plan) plans
on the ensemble's moment-matched mean ``x' = E[f(x, u)]``; in between the action is
``clip(U_j + K_j (x - X_j))`` from the plan's feedback gains (:class:`~mbrl_agents.control.mpc.MPC`).
Planning runs in float64 (the ensemble's networks stay float32; Jacobians come through autograd).
"""

from __future__ import annotations

from dataclasses import fields
from typing import Any

import torch
from torch import Tensor

from mbrl_agents.agents.base import ModelBasedAlgorithm
from mbrl_agents.agents.pets import EnsemblePolicy, ensemble_overrides
from mbrl_agents.control import ILQRConfig, ilqr
from mbrl_agents.control.mpc import MPC, MPCConfig
from mbrl_agents.models.data import Transitions
from mbrl_agents.models.ensemble import EnsembleConfig
from mbrl_agents.models.gp import GPConfig, GPDynamics
from mbrl_agents.types import PlanResult

#: The models iLQR can plan on: the probabilistic ensemble's mean, or a GP's posterior mean.
MODELS = ("ensemble", "gp")


class ILQRPolicy(EnsemblePolicy):
    """iLQR-MPC on the ensemble mean.

    Args (beyond :class:`~mbrl_agents.agents.pets.EnsemblePolicy`'s):
        replan_every: re-plan every this many steps (tube feedback in between).
        ilqr_config: :class:`~mbrl_agents.control.ILQRConfig` overrides (``max_iterations`` ...).
        model: ``"ensemble"`` (default) or ``"gp"`` (:class:`~mbrl_agents.models.gp.GPDynamics`).
        gp: :class:`~mbrl_agents.models.gp.GPConfig` overrides for ``model="gp"``.
    """

    def __init__(self, *args: Any, replan_every: int = 1, ilqr_config: dict[str, Any] | None = None,
                 model: str = "ensemble", gp: dict[str, Any] | None = None, **kwargs: Any) -> None:
        if model not in MODELS:
            raise ValueError(f"unknown model {model!r}; valid: {', '.join(MODELS)}")
        self.model_kind, self.gp_overrides = model, dict(gp or {})
        self.replan_every = int(replan_every)
        self.ilqr_overrides = dict(ilqr_config or {})
        super().__init__(*args, **kwargs)
        self.dtype = torch.float64
        valid = {f.name for f in fields(ILQRConfig)}
        bad = sorted(set(self.ilqr_overrides) - valid)
        if bad:
            raise ValueError(f"unknown iLQR setting(s) {bad}; valid: {', '.join(sorted(valid))}")
        values = {"u_min": self.u_low.to(self.device), "u_max": self.u_high.to(self.device),
                  "max_iterations": 5, "final_gains": self.replan_every > 1, **self.ilqr_overrides}
        self.config = ILQRConfig(**values)
        self.mpc_config = MPCConfig(self.horizon, self.replan_every)
        self._mpc: MPC | None = None

    def reset_planner(self) -> None:
        self._mpc = None

    def _build_model(self) -> Any:
        if self.model_kind == "gp":
            valid = {f.name for f in fields(GPConfig)}
            bad = sorted(set(self.gp_overrides) - valid)
            if bad:
                raise ValueError(f"unknown GP setting(s) {bad}; valid: {', '.join(sorted(valid))}")
            return GPDynamics(self.obs_dim, self.act_dim, GPConfig(**self.gp_overrides))
        return super()._build_model()

    def _fit_model(self, data: Transitions) -> dict[str, float]:
        if self.model_kind == "gp":
            return self.model.fit(data)
        return super()._fit_model(data)

    def _new_mpc(self) -> MPC:
        mid = (0.5 * (self.u_low + self.u_high)).to(self.device)
        return MPC(self._solve, self.act_dim, self.mpc_config, self.u_low.to(self.device),
                   self.u_high.to(self.device), initial_action=mid)

    def mean_step(self, x: Tensor, u: Tensor) -> Tensor:
        """The model's mean next observation (differentiable)."""
        return self.model.predict_mean(x, u)

    def _solve(self, x0: Tensor, U0: Tensor) -> PlanResult:
        return ilqr(self.with_termination(self.mean_step), self.cost, x0, U0, self.config)

    def _plan(self, obs: Tensor, starts: Tensor) -> tuple[Tensor, dict[str, float]]:
        if self._mpc is None:
            self._mpc = self._new_mpc()
        if bool(starts.any()):
            self._mpc.reset(starts)
        x = self.planning_state(obs.to(self.dtype))
        before = self._mpc.plan
        u = self._mpc.act(x)
        plan = self._mpc.plan
        assert plan is not None
        info = {"replanned": float(plan is not before)}
        if plan is not before:
            info.update(iterations=float(plan.iterations), predicted_return=float(-plan.cost.mean()))
        return u, info

    def _planner_state(self) -> dict[str, Any]:
        if self._mpc is None or self._mpc.plan is None:
            return {"plan": None}
        p = self._mpc.plan
        return {"plan": {"X": p.X, "U": p.U, "K": p.K, "cost": p.cost}, "since": self._mpc.steps_since_plan}

    def _load_planner_state(self, state: dict[str, Any]) -> None:
        self._mpc = None
        if state["plan"] is None:
            return
        self._mpc = self._new_mpc()
        p = state["plan"]
        plan = PlanResult(p["X"], p["U"], p["K"], None, p["cost"], 0,
                          torch.zeros(p["cost"].shape, dtype=torch.bool), {})
        self._mpc.restore(plan, int(state["since"]))


class ILQR(ModelBasedAlgorithm):
    """iLQR-MPC on a learned probabilistic ensemble's mean (``--algo ilqr``).

    Args:
        env: env id, env or VecEnv (flat Box observations, Box actions).
        horizon: planning horizon H (steps).
        replan_every: re-plan every this many steps; the plan's tube acts in between.
        max_iterations: iLQR iterations per re-plan (warm-started).
        model: ``"ensemble"`` (the probabilistic ensemble's mean) or ``"gp"`` (a GP per state dim).
        ensemble: :class:`~mbrl_agents.models.ensemble.EnsembleConfig` or a dict of overrides of
            :data:`~mbrl_agents.agents.pets.DEFAULT_ENSEMBLE`.
        gp: :class:`~mbrl_agents.models.gp.GPConfig` settings for ``model="gp"``.
        ilqr_config: further :class:`~mbrl_agents.control.ILQRConfig` settings.
        learning_starts: uniform-random steps before the first fit.
        refit_every: refit the model every this many env steps.
        reward: learned-reward settings for envs without a known reward.
        buffer_size, tensorboard_log, verbose, device, seed: as in SB3.
    """

    policy_class_default = ILQRPolicy

    def __init__(self, env: Any, horizon: int = 30, replan_every: int = 1, max_iterations: int = 5,
                 model: str = "ensemble", ensemble: EnsembleConfig | dict[str, Any] | None = None,
                 gp: dict[str, Any] | None = None,
                 ilqr_config: dict[str, Any] | None = None, learning_starts: int = 200,
                 refit_every: int = 50, reward: dict[str, Any] | None = None,
                 buffer_size: int = 1_000_000, tensorboard_log: str | None = None, verbose: int = 0,
                 device: torch.device | str = "auto", seed: int | None = None, policy: Any = None,
                 _init_setup_model: bool = True) -> None:
        policy_kwargs = {"horizon": int(horizon), "replan_every": int(replan_every), "model": model,
                         "gp": dict(gp or {}),
                         "ilqr_config": {"max_iterations": int(max_iterations), **(ilqr_config or {})},
                         "ensemble": ensemble_overrides(ensemble), "reward": dict(reward or {})}
        super().__init__(env, policy_kwargs=policy_kwargs, learning_starts=learning_starts,
                         refit_every=refit_every, buffer_size=buffer_size, tensorboard_log=tensorboard_log,
                         verbose=verbose, device=device, seed=seed, policy=policy,
                         _init_setup_model=_init_setup_model)


__all__ = ["ILQR", "ILQRPolicy"]
