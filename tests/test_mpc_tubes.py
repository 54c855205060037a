"""Receding-horizon control and policy tubes on the true pendulum: swing up and hold."""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import pytest
import torch

from envs.pendulum_swingup import dynamics, reward, wrap_angle
from mbrl_agents.control import CEMConfig, ICEMConfig, ILQRConfig, MPPIConfig, cem, icem, ilqr, mppi
from mbrl_agents.control.mpc import MPC, MPCConfig, shift
from mbrl_agents.control.tubes import TubeLibrary, TubePolicy
from mbrl_agents.types import PlanResult

F64 = torch.float64


def _cost(x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    return -reward(x, u)


def _diff(x: torch.Tensor, X: torch.Tensor) -> torch.Tensor:
    d = x - X
    return torch.stack((wrap_angle(d[..., 0]), d[..., 1]), dim=-1)


def _hanging(seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.tensor([math.pi, 0.0], dtype=F64) + torch.rand(2, generator=g, dtype=F64) * 0.1 - 0.05


def _closed_loop(mpc: MPC, x: torch.Tensor, steps: int = 200) -> tuple[float, torch.Tensor]:
    ret, phis = 0.0, []
    for _ in range(steps):
        u = mpc.act(x)
        assert float(u.abs().max()) <= 3.0
        ret += float(reward(x, u))
        x = dynamics(x, u)
        phis.append(x)
    return ret, torch.stack(phis)


def test_shift() -> None:
    U = torch.arange(5.0).reshape(5, 1)
    assert shift(U, 2)[:, 0].tolist() == [2.0, 3.0, 4.0, 4.0, 4.0]
    assert torch.equal(shift(U, 0), U)
    assert shift(U.expand(3, 5, 1), 1).shape == (3, 5, 1)


BOX = {"u_min": -3.0, "u_max": 3.0}
#: name -> (planner factory, horizon): small budgets that still swing up (the benchmarks use larger
#: ones). A sampling planner draws from one generator for the whole episode, as the agents do: a
#: generator re-seeded at every decision repeats the same noise at every step, whose bias made the
#: held angle of iCEM range over 0.04-0.22 rad across seeds (0.04-0.08 with one generator).
PLANNERS: dict[str, tuple[Callable[[torch.Generator], Callable[..., Any]], int]] = {
    "ilqr": (lambda gen: lambda x0, U0: ilqr(dynamics, _cost, x0, U0, ILQRConfig(max_iterations=1, **BOX)),
             30),
    "cem": (lambda gen: lambda x0, U0: cem(dynamics, _cost, x0, U0,
                                           CEMConfig(population=200, num_elites=20, iterations=3,
                                                     init_std=2.0, **BOX), generator=gen), 40),
    "icem": (lambda gen: lambda x0, U0: icem(dynamics, _cost, x0, U0,
                                             ICEMConfig(population=150, iterations=3, init_std=2.0, **BOX),
                                             generator=gen), 40),
    "mppi": (lambda gen: lambda x0, U0: mppi(dynamics, _cost, x0, U0,
                                             MPPIConfig(population=500, noise_sigma=2.0, **BOX),
                                             generator=gen), 30),
}


@pytest.mark.parametrize("name", sorted(PLANNERS))
def test_mpc_swings_up_and_holds(name: str) -> None:
    make, horizon = PLANNERS[name]
    planner = make(torch.Generator().manual_seed(0))
    mpc = MPC(planner, 1, MPCConfig(horizon=horizon), u_min=-3.0, u_max=3.0, state_diff=_diff)
    ret, X = _closed_loop(mpc, _hanging())
    last = X[-50:]
    assert float(wrap_angle(last[:, 0]).abs().max()) < 0.15, "does not hold it upright"
    assert float(last[:, 1].abs().max()) < 0.3
    # random actions score about -1,900; staying down -1,970; a swing-up within ~3 s about -700
    assert ret > -750.0


def test_replanning_every_k_steps_acts_through_the_tube() -> None:
    calls = []

    def planner(x0: torch.Tensor, U0: torch.Tensor):
        calls.append(U0.clone())
        return ilqr(dynamics, _cost, x0, U0, ILQRConfig(max_iterations=3, **BOX))

    mpc = MPC(planner, 1, MPCConfig(horizon=40, replan_every=4), u_min=-3.0, u_max=3.0, state_diff=_diff)
    ret, X = _closed_loop(mpc, _hanging(1))
    assert len(calls) == 50
    assert float(wrap_angle(X[-1, 0]).abs()) < 0.1
    assert ret > -750.0
    mpc.reset()
    assert mpc.plan is None


def test_tube_feedback_rejects_a_perturbation() -> None:
    x0 = torch.tensor([math.pi, 0.0], dtype=F64)

    def final(x: torch.Tensor) -> torch.Tensor:
        return 100.0 * (wrap_angle(x[..., 0]) ** 2 + 0.1 * x[..., 1] ** 2)

    plan = ilqr(dynamics, _cost, x0, torch.ones(80, 1, dtype=F64), ILQRConfig(u_min=-3.0, u_max=3.0),
                final_cost=final)
    tube = TubePolicy.from_plan(plan, torch.tensor([-3.0], dtype=F64), torch.tensor([3.0], dtype=F64), _diff)
    start = x0 + torch.tensor([0.1, -0.1], dtype=F64)
    x_open, x_tube = start.clone(), start.clone()
    for t in range(80):
        x_open = dynamics(x_open, plan.U[t])
        x_tube = dynamics(x_tube, tube(x_tube, t))
    err_open = float(_diff(x_open, plan.X[-1]).norm())
    err_tube = float(_diff(x_tube, plan.X[-1]).norm())
    assert err_tube < 0.1 < err_open


def test_tube_library_is_a_global_policy_without_replanning() -> None:
    phis = torch.linspace(-math.pi, math.pi, 5, dtype=F64)[:-1]
    starts = torch.stack(torch.meshgrid(phis, torch.tensor([-2.0, 0.0, 2.0], dtype=F64), indexing="ij"), -1)
    starts = starts.reshape(-1, 2)  # 12 start states
    mpc = MPC(PLANNERS["ilqr"][0](torch.Generator()), 1, MPCConfig(horizon=30), u_min=-3.0, u_max=3.0,
              state_diff=_diff)
    weights = torch.tensor([1.0, 0.1], dtype=F64)
    library = TubeLibrary.from_mpc(mpc, dynamics, starts, steps=100, weights=weights)
    assert library.X.shape == (12, 101, 2) and library.K.shape == (12, 100, 1, 2)
    g = torch.Generator().manual_seed(2024)  # 50 held-out starts, anywhere in the state space
    x = torch.stack((torch.rand(50, generator=g, dtype=F64) * 2 * math.pi - math.pi,
                     torch.rand(50, generator=g, dtype=F64) * 4 - 2), dim=-1)
    for _ in range(200):
        u = library(x)
        assert float(u.abs().max()) <= 3.0
        x = dynamics(x, u)
    up = (wrap_angle(x[:, 0]).abs() < 0.1) & (x[:, 1].abs() < 0.3)
    assert float(up.double().mean()) >= 0.9


def test_bad_input() -> None:
    with pytest.raises(ValueError, match="replan_every"):
        MPCConfig(horizon=5, replan_every=6)
    with pytest.raises(ValueError, match="horizon"):
        MPCConfig(horizon=0)
    mpc = MPC(PLANNERS["ilqr"][0](torch.Generator()), 1)
    with pytest.raises(ValueError, match="non-finite"):
        mpc.act(torch.tensor([math.nan, 0.0], dtype=F64))
    with pytest.raises(ValueError, match="tube shapes"):
        TubePolicy(torch.zeros(5, 2), torch.zeros(5, 1), torch.zeros(5, 1, 2))
    cfg = CEMConfig(population=20, num_elites=5, iterations=1)
    plan = cem(dynamics, _cost, _hanging(), torch.zeros(10, 1, dtype=F64), cfg)
    with pytest.raises(ValueError, match="no feedback gains"):
        TubePolicy.from_plan(plan)


def test_tube_library_build_from_open_loop_ilqr() -> None:
    starts = torch.tensor([[0.5, 0.0], [-0.5, 0.0], [0.2, 1.0]], dtype=F64)
    library, plans = TubeLibrary.build(dynamics, _cost, starts, torch.zeros(20, 1, dtype=F64),
                                       ILQRConfig(max_iterations=20, **BOX), state_diff=_diff)
    assert library.X.shape == (3, 21, 2) and library.K.shape == (3, 20, 1, 2)
    assert library.weights is not None and library.weights.tolist() == [1.0, 1.0]
    assert library.u_min is not None and library.u_min.tolist() == [-3.0]
    torch.testing.assert_close(library.X, plans.X)
    # on its own tube points the library acts exactly as the plans do
    for t in range(20):
        torch.testing.assert_close(library(plans.X[:, t]), plans.U[:, t])


def test_reset_with_a_mask_forgets_only_those_plans() -> None:
    calls: list[torch.Tensor] = []

    def planner(x0: torch.Tensor, U0: torch.Tensor) -> PlanResult:
        calls.append(U0.clone())
        U = U0 + 1.0
        X = x0[..., None, :].expand(*x0.shape[:-1], U.shape[-2] + 1, x0.shape[-1])
        return PlanResult(X, U, None, None, torch.zeros(x0.shape[:-1]), 1,
                          torch.ones(x0.shape[:-1], dtype=torch.bool), {})

    mpc = MPC(planner, 1, MPCConfig(horizon=3, replan_every=2))
    x = torch.zeros(2, 2)
    mpc.act(x)
    mpc.reset(torch.tensor([True, False]))
    mpc.act(x)  # forced re-plan although replan_every=2
    assert len(calls) == 2
    torch.testing.assert_close(calls[1][0], torch.zeros(3, 1))  # forgotten: the initial action
    torch.testing.assert_close(calls[1][1], torch.ones(3, 1))   # kept: the shifted plan
    mpc.reset()
    assert mpc.plan is None


def test_warm_states_hand_the_shifted_plan_states_to_the_planner() -> None:
    calls: list[torch.Tensor | None] = []

    def planner(x0: torch.Tensor, U0: torch.Tensor, X0: torch.Tensor | None = None) -> PlanResult:
        calls.append(None if X0 is None else X0.clone())
        H = U0.shape[-2]
        X = x0[..., None, :] + torch.arange(H + 1, dtype=x0.dtype)[:, None]  # X_t = x0 + t
        return PlanResult(X, U0, None, None, torch.zeros(x0.shape[:-1]), 1,
                          torch.ones(x0.shape[:-1], dtype=torch.bool), {})

    mpc = MPC(planner, 1, MPCConfig(horizon=4, replan_every=2, warm_states=True))
    x = torch.zeros(2, 1)
    mpc.act(x)
    mpc.act(x)
    mpc.act(x + 10.0)  # re-plan: the states of the first plan, shifted by the two steps taken
    assert calls[0] is None and len(calls) == 2
    X0 = calls[1]
    assert X0 is not None and X0.shape == (2, 5, 1)
    torch.testing.assert_close(X0[0, :, 0], torch.tensor([2.0, 3.0, 4.0, 4.0, 4.0]))
    mpc.reset(torch.tensor([True, False]))  # a reset system's states belong to its old episode
    mpc.act(x)
    assert calls[2] is None
    mpc.act(x)
    mpc.act(x)
    assert calls[3] is not None
    # without the setting the planner is called as before, with (x0, U0) only
    plain: list[int] = []
    mpc = MPC(lambda x0, U0: plain.append(1) or planner(x0, U0), 1, MPCConfig(horizon=4, replan_every=1))
    for _ in range(3):
        mpc.act(x)
    assert len(plain) == 3
