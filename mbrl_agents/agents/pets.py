"""PETS (Chua et al. 2018): a probabilistic ensemble, TS-infinity particles and CEM/iCEM/MPPI MPC.

Each decision samples action sequences ``(B, P, H, m)``, rolls every one out from ``K`` particles
per env through the ensemble (particle ``j`` always follows elite ``j mod E``: TS-infinity, with
the aleatoric noise of its member), scores it by the mean return over its particles under the
env's reward, and executes the first action of the best plan; the plan, shifted by one step,
warm-starts the next decision (iCEM also keeps its shifted elites).
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor

from mbrl_agents.agents.base import ModelBasedAlgorithm, MPCPolicy
from mbrl_agents.agents.forward_models import (
    DEFAULT_ENSEMBLE,
    ensemble_config,
    ensemble_model,
    ensemble_overrides,
)
from mbrl_agents.configs import build_config
from mbrl_agents.control import CEMConfig, ICEMConfig, MPPIConfig, cem, icem, mppi
from mbrl_agents.control.mpc import MPC, MPCConfig
from mbrl_agents.models.ensemble import EnsembleConfig, GaussianEnsemble
from mbrl_agents.models.structured import StructuredModel
from mbrl_agents.types import PlanResult

PLANNERS: dict[str, Any] = {"icem": (icem, ICEMConfig), "cem": (cem, CEMConfig), "mppi": (mppi, MPPIConfig)}


class PETSPolicy(MPCPolicy):
    """Sampling-based MPC on the ensemble with TS-infinity particles.

    Args (beyond :class:`~mbrl_agents.agents.base.PlannerPolicy`'s):
        ensemble: :class:`EnsembleConfig` overrides.
        planner: ``"icem"``, ``"cem"`` or ``"mppi"``.
        planner_config: overrides of the planner's config (``population``, ``iterations`` ...);
            ``init_std`` / ``noise_sigma`` default to half the half-width of the action box.
        particles: K per sample, a multiple of the number of elites (1 for mean propagation).
        structure: a registered :mod:`~mbrl_agents.models.structured` structure (known physics
            for part of the state; the ensemble learns the rest), or None.
    """

    def __init__(self, *args: Any, planner: str = "icem", planner_config: dict[str, Any] | None = None,
                 particles: int = 5, ensemble: dict[str, Any] | None = None, structure: str | None = None,
                 **kwargs: Any) -> None:
        self.ensemble_overrides = dict(ensemble or {})
        self.structure = structure or None
        if planner not in PLANNERS:
            raise ValueError(f"unknown planner {planner!r}; valid: {', '.join(PLANNERS)}")
        self.planner_name = planner
        self.planner_overrides = dict(planner_config or {})
        self.particles = int(particles)
        super().__init__(*args, **kwargs)
        self.dtype = torch.float32
        n_el = self.ensemble.config.num_elites or self.ensemble.members
        if self.particles < 1 or (self.particles > 1 and self.particles % n_el):
            raise ValueError(f"particles must be 1 or a multiple of the {n_el} elites, got {particles}")
        self.solver, cfg_cls = PLANNERS[planner]
        half = 0.5 * (self.u_high - self.u_low)
        values: dict[str, Any] = {"u_min": self.u_low.tolist(), "u_max": self.u_high.tolist(),
                                  "particles": self.particles, "seed": self.seed_value}
        if cfg_cls is MPPIConfig:
            values["noise_sigma"] = (0.5 * half).tolist()
        else:
            values["init_std"] = (0.5 * half).tolist()
            # the executed plan is the best sample: its own rollout gives the logged predicted
            # return, and the fresh one of the planner's default cost about a third of a decision
            if self.planner_overrides.get("return_best", cfg_cls.return_best):
                values["fresh_rollout"] = False
        self.config = build_config(cfg_cls, {**values, **self.planner_overrides}, planner)
        self.mid = (0.5 * (self.u_low + self.u_high)).to(self.dtype)
        self._rows = [0]  # a list: assigning an attribute of an nn.Module costs ~10 us per model step

    def _build_model(self) -> GaussianEnsemble | StructuredModel:
        config = ensemble_config(self.ensemble_overrides, self.seed_value, self.device)
        return ensemble_model(self.obs_dim, self.act_dim, config, self.structure)

    @property
    def ensemble(self) -> GaussianEnsemble:
        """The probabilistic ensemble (the world model's forward model, or the learned part of a
        structured one)."""
        model = self.world_model.model
        return model.ensemble if isinstance(model, StructuredModel) else self.model_as(GaussianEnsemble)

    def _new_mpc(self) -> MPC:
        # iCEM's shifted elites warm-start the next decision beside the shifted plan
        carry = ("elites",) if self.planner_name == "icem" else ()
        return MPC(self._solve, self.act_dim, MPCConfig(self.horizon, 1, carry=carry),
                   initial_action=self.mid.to(self.device))

    def step(self, x: Tensor, u: Tensor) -> Tensor:
        """One model step of the planner's rollouts (TS-infinity particles or the mean)."""
        self._rows[0] += x.shape[:-1].numel()
        model: Any = self.world_model.model  # the ensemble, or a structured model around it
        if self.particles > 1:
            return model.sample_particles(x, u, self.generator)  # type: ignore[no-any-return]
        return model.predict_mean(x, u)  # type: ignore[no-any-return]

    def _solve(self, x0: Tensor, U0: Tensor, **warm: Tensor) -> PlanResult:
        self._rows[0] = 0
        wm = self.world_model
        return self.solver(wm.planning_step(self.step), self.cost, x0, U0, self.config,
                           generator=self.generator, final_cost=wm.final_cost, **warm)

    def _plan_info(self, mpc: MPC) -> dict[str, float]:
        plan = mpc.plan
        assert plan is not None
        return {"iterations": float(plan.iterations), "predicted_return": float(-plan.cost.mean()),
                "model_rows": float(self._rows[0])}


class PETS(ModelBasedAlgorithm):
    """PETS: probabilistic ensemble + trajectory sampling + CEM/iCEM/MPPI MPC (``--algo pets``).

    Args:
        env: env id, env or VecEnv (flat Box observations, Box actions).
        horizon: planning horizon H (steps).
        planner: ``"icem"`` (default), ``"cem"`` or ``"mppi"``.
        population: samples per planner iteration (iCEM: of the first iteration).
        iterations: planner iterations per decision.
        particles: TS-infinity particles per sample (a multiple of the ensemble's elites).
        ensemble: :class:`~mbrl_agents.models.ensemble.EnsembleConfig` or a dict of overrides of
            :data:`DEFAULT_ENSEMBLE`.
        planner_config: further planner settings (e.g. ``num_elites``, ``beta``, ``lambda_``).
        structure: known physics for part of the state (:data:`~mbrl_agents.models.structured.STRUCTURES`,
            e.g. ``"ball_paddle"``); the ensemble learns the other dims. None: a black box.
        learning_starts: uniform-random steps before the first fit.
        refit_every: refit the ensemble every this many env steps.
        reward: :class:`~mbrl_agents.models.reward.RewardConfig` overrides for envs without a
            known reward.
        buffer_size, tensorboard_log, verbose, device, seed: as in SB3.
        threads: torch threads inside ``learn`` / ``predict`` (``"auto"``: 1 on the CPU; None: leave
            torch's setting), restored afterwards.
    """

    policy_class_default = PETSPolicy

    def __init__(self, env: Any, horizon: int = 30, planner: str = "icem", population: int = 100,
                 iterations: int = 3, particles: int = 5,
                 ensemble: EnsembleConfig | dict[str, Any] | None = None,
                 planner_config: dict[str, Any] | None = None, learning_starts: int = 200,
                 refit_every: int = 50, reward: dict[str, Any] | None = None, structure: str | None = None,
                 buffer_size: int = 1_000_000, tensorboard_log: str | None = None, verbose: int = 0,
                 device: torch.device | str = "auto", seed: int | None = None, policy: Any = None,
                 threads: int | str | None = "auto", _init_setup_model: bool = True) -> None:
        planner_config = {"population": int(population), "iterations": int(iterations),
                          **(planner_config or {})}
        policy_kwargs = {"horizon": int(horizon), "planner": planner, "planner_config": planner_config,
                         "particles": int(particles), "ensemble": ensemble_overrides(ensemble),
                         "reward": dict(reward or {}), "structure": structure}
        super().__init__(env, policy_kwargs=policy_kwargs, learning_starts=learning_starts,
                         refit_every=refit_every, buffer_size=buffer_size, tensorboard_log=tensorboard_log,
                         verbose=verbose, device=device, seed=seed, policy=policy, threads=threads,
                         _init_setup_model=_init_setup_model)


__all__ = ["DEFAULT_ENSEMBLE", "PETS", "PETSPolicy"]
