"""iLQR-MPC on a learned model's mean, acting through the plan's tube between re-plans.

Every ``replan_every`` steps, iLQR (box-DDP, warm-started with the shifted previous plan) plans
on the ensemble's moment-matched mean ``x' = E[f(x, u)]``; in between the action is
``clip(U_j + K_j (x - X_j))`` from the plan's feedback gains (:class:`~mbrl_agents.control.mpc.MPC`).
Planning runs in float64; the ensemble's network runs in float32, the dtype it was trained in,
with its elite weights bound once per solve, and its Jacobians come from one forward-mode pass
(:class:`~mbrl_agents.models.ensemble.MeanDynamics`) rather than autograd.

A plan without a warm start -- the first decision of an episode, and the first after every refit
of the model, whose old plan was made on another model -- is a **multi-start** solve: iLQR runs
from several initial action sequences at once (one batched :func:`~mbrl_agents.control.ilqr`
call: the mid action, the two bounds held constant, seeded uniform-random sequences, and the old
plan where there is one) and the lowest-cost plan is kept. Why: from a cold start in mid-swing the
zero sequence can stall in a poor local minimum of the swing-up (exact model, horizon 40, 3
iterations, ``phi = 2.2, phi_dot = 3``: cost 237 from zeros, 139 from the upper bound held; a
learned model after 600 steps showed the same, 237 against 139, even after 30 iterations), while
along a warm-started closed loop the plan stays at the best of such a batch. The refits every few
dozen steps made these cold starts frequent during training.
"""

from __future__ import annotations

from dataclasses import replace
from typing import Any

import torch
from torch import Tensor

from mbrl_agents.agents.base import ModelBasedAlgorithm, MPCPolicy
from mbrl_agents.agents.forward_models import build_forward_model, ensemble_overrides
from mbrl_agents.configs import build_config
from mbrl_agents.control import ILQRConfig, ilqr
from mbrl_agents.control.mpc import MPC, MPCConfig
from mbrl_agents.models.ensemble import EnsembleConfig
from mbrl_agents.types import Dynamics, PlanResult

#: The models iLQR can plan on: the probabilistic ensemble's mean, or a GP's posterior mean.
MODELS = ("ensemble", "gp")


def best_of(result: PlanResult) -> tuple[PlanResult, Tensor]:
    """The lowest-cost plan per problem of a multi-start solve.

    Args:
        result: an :func:`~mbrl_agents.control.ilqr` result over ``(S, B)`` problems: ``S``
            initial action sequences for each of ``B`` systems.

    Returns:
        ``(plan, index)``: the plan over ``(B,)`` made of each system's cheapest start (the first
        of equal ones) and the index ``(B,)`` of that start.
    """
    index = torch.argmin(result.cost, dim=0)  # argmin returns the first of equal minima

    def pick(t: Tensor) -> Tensor:
        idx = index.view(1, -1, *([1] * (t.dim() - 2))).expand(1, *t.shape[1:])
        return torch.gather(t, 0, idx)[0]

    plan = PlanResult(
        X=pick(result.X), U=pick(result.U),
        K=None if result.K is None else pick(result.K), k=None if result.k is None else pick(result.k),
        cost=pick(result.cost), iterations=result.iterations, converged=pick(result.converged),
        info={"start": index, "start_costs": result.cost},
    )
    return plan, index


class ILQRPolicy(MPCPolicy):
    """iLQR-MPC on the ensemble mean, with multi-start solves where no warm start exists.

    Args (beyond :class:`~mbrl_agents.agents.base.PlannerPolicy`'s):
        replan_every: re-plan every this many steps (tube feedback in between).
        ilqr_config: :class:`~mbrl_agents.control.ILQRConfig` overrides (``max_iterations`` ...).
        multi_start: initial action sequences of a plan without a warm start (episode start, or
            the first decision after a refit): the mid action, the lower and the upper bound held
            constant, then uniform-random sequences drawn from the policy's seeded generator
            (fewer than 3 take the first ones of this list); after a refit the old plan, shifted,
            is one more. 1 is a single cold start from the mid action.
        multi_start_iterations: iLQR iterations of such a solve (warm re-plans run
            ``max_iterations``).
        real_time: warm re-plans linearise around the previous plan's states, shifted, instead of
            re-simulating its actions first (:func:`~mbrl_agents.control.ilqr`'s ``X0``): one
            model rollout fewer per re-plan, about a quarter less time per decision; off by
            default, as on the swing-up it scored lower (see ``hyperparams/ilqr.yml``).
        model: ``"ensemble"`` (default) or ``"gp"`` (:class:`~mbrl_agents.models.gp.GPDynamics`),
            built by :func:`~mbrl_agents.agents.forward_models.build_forward_model`.
        ensemble: :class:`~mbrl_agents.models.ensemble.EnsembleConfig` overrides for ``model="ensemble"``.
        gp: :class:`~mbrl_agents.models.gp.GPConfig` overrides for ``model="gp"``.
        structure: with ``model="ensemble"``, a registered
            :mod:`~mbrl_agents.models.structured` structure the ensemble completes (its mean is
            differentiated by autograd, contacts included), or None.

    Raises:
        ValueError: for an unknown model or iLQR setting, ``multi_start`` /
            ``multi_start_iterations`` below 1, or a structure with ``model="gp"``.
    """

    #: a refit keeps the old plan as one start of the next (multi-start) solve
    invalidate_on_refit = True

    def __init__(self, *args: Any, replan_every: int = 1, ilqr_config: dict[str, Any] | None = None,
                 multi_start: int = 6, multi_start_iterations: int = 3, real_time: bool = False,
                 model: str = "ensemble", ensemble: dict[str, Any] | None = None,
                 gp: dict[str, Any] | None = None, structure: str | None = None,
                 **kwargs: Any) -> None:
        if model not in MODELS:
            raise ValueError(f"unknown model {model!r}; valid: {', '.join(MODELS)}")
        self.structure = structure or None  # (build_forward_model refuses one with model="gp")
        if int(multi_start) < 1 or int(multi_start_iterations) < 1:
            raise ValueError(f"need multi_start >= 1 and multi_start_iterations >= 1, got {multi_start}, "
                             f"{multi_start_iterations}")
        self.model_kind = model
        self.model_overrides = dict((ensemble if model == "ensemble" else gp) or {})
        self.replan_every = int(replan_every)
        self.multi_start = int(multi_start)
        self.ilqr_overrides = dict(ilqr_config or {})
        super().__init__(*args, **kwargs)
        self.dtype = torch.float64
        # A plan that terminates has a tail in which the actions change nothing (its cost is 0
        # after the alive flag drops): Q_uu is singular there, so a plain Newton first iteration
        # (mu 0) is rejected at every solve; start from the smallest regularisation instead.
        mu_init = ILQRConfig.mu_min if self.has_termination else ILQRConfig.mu_init
        values = {"u_min": self.u_low.to(self.device), "u_max": self.u_high.to(self.device),
                  "max_iterations": 5, "final_gains": self.replan_every > 1, "mu_init": mu_init,
                  **self.ilqr_overrides}
        self.config = build_config(ILQRConfig, values, "iLQR")
        self.start_config = replace(self.config, max_iterations=int(multi_start_iterations))
        self.mpc_config = MPCConfig(self.horizon, self.replan_every, warm_states=bool(real_time))
        self.mid = (0.5 * (self.u_low + self.u_high)).to(self.device)  # (m,) centre of the action box

    def _build_model(self) -> Any:
        return build_forward_model(self.model_kind, self.obs_dim, self.act_dim, self.model_overrides,
                                   self.seed_value, self.device, self.structure)

    def _new_mpc(self) -> MPC:
        return MPC(self._solve, self.act_dim, self.mpc_config, self.u_low.to(self.device),
                   self.u_high.to(self.device), initial_action=self.mid, cold_planner=self.plan_multi_start)

    def mean_dynamics(self, like: Tensor) -> Dynamics:
        """The model's mean next observation ``(x, u) -> x'`` (differentiable) for states like ``like``.

        Made once per solve: the ensemble's has its folded weights bound and runs its network in
        float32, the dtype it was trained in, adding the predicted change to the float64 state
        (:meth:`~mbrl_agents.models.ensemble.GaussianEnsemble.mean_function`).
        """
        bind = getattr(self.model, "mean_function", None)
        if bind is not None:
            return bind(like.dtype, like.device, torch.float32)  # type: ignore[no-any-return]
        mean = getattr(self.model, "predict_mean", None)
        if mean is not None:
            return mean  # type: ignore[no-any-return]
        model = self.model
        return lambda x, u: model.predict(x, u)[0]

    def _solve(self, x0: Tensor, U0: Tensor, config: ILQRConfig | None = None,
               X0: Tensor | None = None) -> PlanResult:
        dynamics = self.world_model.planning_step(self.mean_dynamics(x0))
        return ilqr(dynamics, self.cost, x0, U0, config or self.config, X0=X0,
                    final_cost=self.world_model.final_cost)

    def initial_sequences(self, batch: int, like: Tensor) -> Tensor:
        """The ``multi_start`` initial action sequences ``(S, batch, H, m)`` of a cold solve.

        The mid action, the lower and the upper bound (each constant over the horizon), then
        uniform-random sequences in the action box from the policy's generator (so a seeded
        policy draws the same ones, and a saved one continues where it stopped).
        """
        H, m, S = self.horizon, self.act_dim, self.multi_start
        lo, hi = self.u_low.to(like), self.u_high.to(like)
        constants = [self.mid.to(like), lo, hi][:S]
        seqs = [c.expand(batch, H, m) for c in constants]
        if S > len(constants):
            draw = torch.rand(S - len(constants), batch, H, m, generator=self.generator,
                              dtype=torch.float64, device=self.generator.device)
            seqs.extend(lo + draw.to(like) * (hi - lo))
        return torch.stack(seqs)

    def plan_multi_start(self, x: Tensor, warm: Tensor | None = None) -> PlanResult:
        """Solves from every initial sequence (and ``warm``) in one batched call; keeps the cheapest.

        The MPC's cold planner: it runs at episode starts and at the first decision after a refit.

        Args:
            x: ``(B, n)`` planning states.
            warm: ``(B, H, m)`` warm starts to try too (e.g. the plans made before a refit, shifted;
                rows of systems whose episode begins hold the mid action), or None.

        Returns:
            The best plan per system, over ``(B,)``; ``info["start"]`` is its index (0 is ``warm``
            when given, else the mid action).
        """
        U0 = self.initial_sequences(x.shape[0], x)
        if warm is not None:
            U0 = torch.cat((warm.to(U0)[None], U0), dim=0)
        result = self._solve(x.expand(U0.shape[0], *x.shape), U0, self.start_config)
        return best_of(result)[0]

    def _plan_info(self, mpc: MPC) -> dict[str, float]:
        return {**super()._plan_info(mpc), "multi_start": float(mpc.last_event == "cold")}


class ILQR(ModelBasedAlgorithm):
    """iLQR-MPC on a learned probabilistic ensemble's mean (``--algo ilqr``).

    On the swing-up, what limits the score after a few hundred steps is the model, not the
    solver: with the planner settings that fail there (horizon 40, 3 iterations, re-plan every 2
    steps), iLQR on the exact model returns -529 and, from the hanging state, reaches the learned
    model's best plan from zeros; the learned model, fitted after 250 random steps and one planned
    episode, is biased near upright and the eval episode falls back. The tuned settings
    (``hyperparams/ilqr.yml``) therefore plan from fewer random steps and iterate once per step.

    Args:
        env: env id, env or VecEnv (flat Box observations, Box actions).
        horizon: planning horizon H (steps).
        replan_every: re-plan every this many steps; the plan's tube acts in between.
        max_iterations: iLQR iterations per (warm-started) re-plan.
        multi_start: initial action sequences of a plan without a warm start (episode start, first
            decision after a refit), solved in one batch; the cheapest plan is kept (see
            :class:`ILQRPolicy`).
        multi_start_iterations: iLQR iterations of such a multi-start solve.
        real_time: warm re-plans linearise around the previous plan's states instead of first
            re-simulating its actions (real-time iteration: one model rollout fewer per re-plan,
            about a quarter less time per decision; off by default, see ``hyperparams/ilqr.yml``).
        model: ``"ensemble"`` (the probabilistic ensemble's mean) or ``"gp"`` (a GP per state dim).
        ensemble: :class:`~mbrl_agents.models.ensemble.EnsembleConfig` or a dict of overrides of
            :data:`~mbrl_agents.agents.forward_models.DEFAULT_ENSEMBLE`.
        gp: :class:`~mbrl_agents.models.gp.GPConfig` settings for ``model="gp"``.
        structure: known physics for part of the state (e.g. ``"ball_paddle"``), with the ensemble.
        ilqr_config: further :class:`~mbrl_agents.control.ILQRConfig` settings (e.g.
            ``convexify`` for costs that are concave somewhere; ``mu_init`` defaults to ``mu_min``
            on envs that can terminate, else 0).
        learning_starts: uniform-random steps before the first fit.
        refit_every: refit the model every this many env steps.
        reward: learned-reward settings for envs without a known reward.
        buffer_size, tensorboard_log, verbose, device, seed: as in SB3.
        threads: torch threads inside ``learn`` / ``predict`` (``"auto"``: 1 on the CPU; None: leave
            torch's setting), restored afterwards.
    """

    policy_class_default = ILQRPolicy

    def __init__(self, env: Any, horizon: int = 30, replan_every: int = 1, max_iterations: int = 5,
                 multi_start: int = 6, multi_start_iterations: int = 3, real_time: bool = False,
                 model: str = "ensemble", ensemble: EnsembleConfig | dict[str, Any] | None = None,
                 gp: dict[str, Any] | None = None, structure: str | None = None,
                 ilqr_config: dict[str, Any] | None = None, learning_starts: int = 200,
                 refit_every: int = 50, reward: dict[str, Any] | None = None,
                 buffer_size: int = 1_000_000, tensorboard_log: str | None = None, verbose: int = 0,
                 device: torch.device | str = "auto", seed: int | None = None, policy: Any = None,
                 threads: int | str | None = "auto", _init_setup_model: bool = True) -> None:
        policy_kwargs = {"horizon": int(horizon), "replan_every": int(replan_every), "model": model,
                         "multi_start": int(multi_start),
                         "multi_start_iterations": int(multi_start_iterations),
                         "real_time": bool(real_time),
                         "gp": dict(gp or {}), "structure": structure,
                         "ilqr_config": {"max_iterations": int(max_iterations), **(ilqr_config or {})},
                         "ensemble": ensemble_overrides(ensemble), "reward": dict(reward or {})}
        super().__init__(env, policy_kwargs=policy_kwargs, learning_starts=learning_starts,
                         refit_every=refit_every, buffer_size=buffer_size, tensorboard_log=tensorboard_log,
                         verbose=verbose, device=device, seed=seed, policy=policy, threads=threads,
                         _init_setup_model=_init_setup_model)


__all__ = ["ILQR", "ILQRPolicy", "best_of"]
