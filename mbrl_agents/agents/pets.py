"""PETS (Chua et al. 2018): a probabilistic ensemble, TS-infinity particles and CEM/iCEM/MPPI MPC.

Each decision samples action sequences ``(B, P, H, m)``, rolls every one out from ``K`` particles
per env through the ensemble (particle ``j`` always follows elite ``j mod E``: TS-infinity, with
the aleatoric noise of its member), scores it by the mean return over its particles under the
env's reward, and executes the first action of the best plan; the plan, shifted by one step,
warm-starts the next decision (iCEM also keeps its shifted elites).
"""

from __future__ import annotations

from dataclasses import asdict, fields
from typing import Any

import torch
from torch import Tensor

from mbrl_agents.agents.base import ModelBasedAlgorithm, PlannerPolicy
from mbrl_agents.control import CEMConfig, ICEMConfig, MPPIConfig, cem, icem, mppi
from mbrl_agents.control.mpc import shift
from mbrl_agents.models.data import Transitions
from mbrl_agents.models.ensemble import EnsembleConfig, GaussianEnsemble

PLANNERS: dict[str, Any] = {"icem": (icem, ICEMConfig), "cem": (cem, CEMConfig), "mppi": (mppi, MPPIConfig)}
#: The ensemble the agents use unless told otherwise: PETS' 5 members, but 3 x 64 units (the
#: pendulums need no more, and every unit costs planning time), and minibatches of 32 with up to
#: 200 epochs and patience 20 -- with a few hundred transitions, PETS' batches of 256 give only
#: one or two gradient steps per epoch, and the model stays far from converged.
DEFAULT_ENSEMBLE: dict[str, Any] = {"members": 5, "hidden": (64, 64, 64), "batch_size": 32, "epochs": 200,
                                    "patience": 20, "min_logvar_init": -15.0}


def ensemble_config(overrides: dict[str, Any] | None, seed: int, device: torch.device) -> EnsembleConfig:
    """An :class:`EnsembleConfig` from plain overrides over :data:`DEFAULT_ENSEMBLE`.

    Raises:
        ValueError: for a key that is not a field of the config.
    """
    values = {**DEFAULT_ENSEMBLE, **(overrides or {})}
    valid = {f.name for f in fields(EnsembleConfig)}
    bad = sorted(set(values) - valid)
    if bad:
        raise ValueError(f"unknown ensemble setting(s) {bad}; valid: {', '.join(sorted(valid))}")
    values.setdefault("seed", seed)
    values["device"] = str(device)
    return EnsembleConfig(**values)


def ensemble_overrides(ensemble: EnsembleConfig | dict[str, Any] | None) -> dict[str, Any]:
    """An agent's ``ensemble`` argument as plain overrides (a config's fields, without its device)."""
    if isinstance(ensemble, EnsembleConfig):
        return {k: v for k, v in asdict(ensemble).items() if k != "device"}
    return dict(ensemble or {})


class EnsemblePolicy(PlannerPolicy):
    """A planner policy whose model is a :class:`GaussianEnsemble` (PETS and iLQR agents)."""

    def __init__(self, *args: Any, ensemble: dict[str, Any] | None = None, **kwargs: Any) -> None:
        self.ensemble_overrides = dict(ensemble or {})
        super().__init__(*args, **kwargs)

    def _build_model(self) -> GaussianEnsemble:
        cfg = ensemble_config(self.ensemble_overrides, self.seed_value, self.device)
        return GaussianEnsemble(self.obs_dim, self.act_dim, cfg)

    def _fit_model(self, data: Transitions) -> dict[str, float]:
        metrics = self.model.fit(data)
        keep = ("train_loss", "holdout_nll", "holdout_mse", "epochs")
        out = {k: metrics[k] for k in keep}
        fracs = [v for k, v in metrics.items() if k.startswith("holdout_rmse_delta_frac_")]
        out["holdout_rmse_delta_frac"] = sum(fracs) / max(len(fracs), 1)
        return out


class PETSPolicy(EnsemblePolicy):
    """Sampling-based MPC on the ensemble with TS-infinity particles.

    Args (beyond :class:`PlannerPolicy`'s):
        ensemble: :class:`EnsembleConfig` overrides.
        planner: ``"icem"``, ``"cem"`` or ``"mppi"``.
        planner_config: overrides of the planner's config (``population``, ``iterations`` ...);
            ``init_std`` / ``noise_sigma`` default to half the half-width of the action box.
        particles: K per sample, a multiple of the number of elites (1 for mean propagation).
    """

    def __init__(self, *args: Any, planner: str = "icem", planner_config: dict[str, Any] | None = None,
                 particles: int = 5, **kwargs: Any) -> None:
        if planner not in PLANNERS:
            raise ValueError(f"unknown planner {planner!r}; valid: {', '.join(PLANNERS)}")
        self.planner_name = planner
        self.planner_overrides = dict(planner_config or {})
        self.particles = int(particles)
        super().__init__(*args, **kwargs)
        self.dtype = torch.float32
        n_el = self.model.config.num_elites or self.model.members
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
        values.update(self.planner_overrides)
        valid = {f.name for f in fields(cfg_cls)}
        bad = sorted(set(values) - valid)
        if bad:
            raise ValueError(f"unknown {planner} setting(s) {bad}; valid: {', '.join(sorted(valid))}")
        self.config = cfg_cls(**values)
        self.mid = (0.5 * (self.u_low + self.u_high)).to(self.dtype)
        self._U: Tensor | None = None
        self._elites: Tensor | None = None
        self._rows = [0]  # a list: assigning an attribute of an nn.Module costs ~10 us per model step

    def reset_planner(self) -> None:
        self._U, self._elites = None, None

    def step(self, x: Tensor, u: Tensor) -> Tensor:
        """One model step of the planner's rollouts (TS-infinity particles or the mean)."""
        self._rows[0] += x.shape[:-1].numel()
        if self.particles > 1:
            return self.model.sample_particles(x, u, self.generator)
        return self.model.predict_mean(x, u)

    def _plan(self, obs: Tensor, starts: Tensor) -> tuple[Tensor, dict[str, float]]:
        B, H, m = obs.shape[0], self.horizon, self.act_dim
        x0 = self.planning_state(obs).to(self.dtype)
        fresh = self.mid.to(obs.device).expand(B, H, m).clone()
        if self._U is None or self._U.shape[0] != B:
            U0, elites = fresh, None
        else:
            U0, elites = self._U.clone(), self._elites
            if bool(starts.any()):
                U0[starts] = fresh[starts]
                elites = None
        kwargs: dict[str, Any] = {"generator": self.generator}
        self._rows[0] = 0
        if self.planner_name == "icem":
            kwargs["elites"] = elites
        result = self.solver(self.with_termination(self.step), self.cost, x0, U0, self.config, **kwargs)
        self._U = shift(result.U, 1)
        if self.planner_name == "icem":
            self._elites = shift(result.info["elites"], 1)
        info = {"iterations": float(result.iterations), "predicted_return": float(-result.cost.mean()),
                "model_rows": float(self._rows[0])}
        return result.U[:, 0].to(torch.float64), info

    def _planner_state(self) -> dict[str, Any]:
        return {"U": self._U, "elites": self._elites}

    def _load_planner_state(self, state: dict[str, Any]) -> None:
        self._U, self._elites = state["U"], state["elites"]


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
        learning_starts: uniform-random steps before the first fit.
        refit_every: refit the ensemble every this many env steps.
        reward: :class:`~mbrl_agents.models.reward.RewardConfig` overrides for envs without a
            known reward.
        buffer_size, tensorboard_log, verbose, device, seed: as in SB3.
    """

    policy_class_default = PETSPolicy

    def __init__(self, env: Any, horizon: int = 30, planner: str = "icem", population: int = 100,
                 iterations: int = 3, particles: int = 5,
                 ensemble: EnsembleConfig | dict[str, Any] | None = None,
                 planner_config: dict[str, Any] | None = None, learning_starts: int = 200,
                 refit_every: int = 50, reward: dict[str, Any] | None = None,
                 buffer_size: int = 1_000_000, tensorboard_log: str | None = None, verbose: int = 0,
                 device: torch.device | str = "auto", seed: int | None = None, policy: Any = None,
                 _init_setup_model: bool = True) -> None:
        planner_config = {"population": int(population), "iterations": int(iterations),
                          **(planner_config or {})}
        policy_kwargs = {"horizon": int(horizon), "planner": planner, "planner_config": planner_config,
                         "particles": int(particles), "ensemble": ensemble_overrides(ensemble),
                         "reward": dict(reward or {})}
        super().__init__(env, policy_kwargs=policy_kwargs, learning_starts=learning_starts,
                         refit_every=refit_every, buffer_size=buffer_size, tensorboard_log=tensorboard_log,
                         verbose=verbose, device=device, seed=seed, policy=policy,
                         _init_setup_model=_init_setup_model)


__all__ = ["DEFAULT_ENSEMBLE", "PETS", "EnsemblePolicy", "PETSPolicy", "ensemble_config",
           "ensemble_overrides"]
