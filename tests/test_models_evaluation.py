"""Open-loop prediction errors (mbrl_agents.models.evaluation) against closed forms and brute force."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from mbrl_agents.models.evaluation import open_loop_errors, windows_with

ROOT = Path(__file__).resolve().parent.parent


def _linear_episode(T: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    A = torch.eye(3, dtype=torch.float64) + 0.1 * torch.randn(3, 3, generator=g, dtype=torch.float64)
    B = torch.randn(3, 2, generator=g, dtype=torch.float64)
    act = torch.randn(T, 2, generator=g, dtype=torch.float64)
    obs = [torch.randn(3, generator=g, dtype=torch.float64)]
    for t in range(T):
        obs.append(A @ obs[-1] + B @ act[t])
    return torch.stack(obs), act, A, B


def test_exact_model_has_no_error() -> None:
    obs, act, A, B = _linear_episode(20)
    errs = open_loop_errors(lambda x, u: x @ A.T + u @ B.T, obs, act, [1, 4, 20])
    assert sorted(errs) == [1, 4, 20]
    for k, e in errs.items():
        assert e.shape == (20 - k + 1, 3)
        assert torch.allclose(e, torch.zeros_like(e), atol=1e-10)


def test_biased_model_matches_the_closed_form() -> None:
    """A model off by a constant c per step is off by sum_{j<k} A^j c after k steps, from any start."""
    obs, act, A, B = _linear_episode(15, seed=1)
    c = torch.tensor([0.3, -0.2, 0.1], dtype=torch.float64)
    errs = open_loop_errors(lambda x, u: x @ A.T + u @ B.T + c, obs, act, [1, 2, 7])
    for k, e in errs.items():
        expected = sum(torch.linalg.matrix_power(A, j) @ c for j in range(k))
        assert torch.allclose(e, expected.expand_as(e), atol=1e-10), k


def test_brute_force_rollout_from_each_start() -> None:
    obs, act, A, B = _linear_episode(12, seed=2)

    def model(x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:  # nonlinear, so rows must not mix
        return torch.tanh(x @ A.T) + u @ B.T

    errs = open_loop_errors(model, obs, act, [3, 12])
    for k, e in errs.items():
        for i in range(12 - k + 1):
            x = obs[i]
            for j in range(k):
                x = model(x[None], act[i + j][None])[0]
            assert torch.allclose(e[i], x - obs[i + k], atol=1e-12), (k, i)


def test_bad_input_is_refused() -> None:
    obs, act, A, B = _linear_episode(5)
    with pytest.raises(ValueError, match="1..5"):
        open_loop_errors(lambda x, u: x, obs, act, [6])
    with pytest.raises(ValueError, match="need obs"):
        open_loop_errors(lambda x, u: x, obs[:-1], act, [1])

    def diverging(x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        out = x * 1e200
        return out

    with pytest.raises(ValueError, match="not finite at open-loop step 2"):
        open_loop_errors(diverging, obs, act, [3])


def test_windows_with_against_brute_force() -> None:
    flags = torch.tensor([False, True, False, False, False, True, False])
    for k in (1, 2, 3, 7):
        got = windows_with(flags, k)
        want = torch.tensor([bool(flags[i:i + k].any()) for i in range(len(flags) - k + 1)])
        assert torch.equal(got, want), k


def _script() -> object:
    spec = importlib.util.spec_from_file_location("ball_paddle_model_error", ROOT / "scripts" /
                                                  "ball_paddle_model_error.py")
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod
    spec.loader.exec_module(mod)
    return mod


def test_model_error_script_splits_contact_windows() -> None:
    """The script's RMSEs: zero for the exact flight model in flight windows, and windows counted
    by whether they hold a step where the ball's vertical velocity jumps."""
    mod: object = _script()
    T, g, dt = 30, 9.81, 0.02
    obs = np.zeros((T + 1, 21), dtype=np.float32)
    obs[0, 2], obs[0, 5] = 0.3, 0.0
    for t in range(T):  # ballistic, with one bounce (vz flipped) in step 10
        vz = -obs[t, 5] if t == 10 else obs[t, 5] - g * dt
        obs[t + 1, 5], obs[t + 1, 2] = vz, obs[t, 2] + dt * vz
    contacts = mod.contact_steps(obs)  # type: ignore[attr-defined]
    assert contacts.nonzero()[0].tolist() == [10]

    def flight(x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        nxt = x.clone()
        nxt[:, 5] = x[:, 5] - g * dt
        nxt[:, 2] = x[:, 2] + dt * nxt[:, 5]
        return nxt

    run = {"obs": obs, "act": np.zeros((T, 3), dtype=np.float32)}
    rows = {(r["k"], r["windows"]): r for r in mod.error_rows(flight, [run], [1, 5])}  # type: ignore[attr-defined]
    assert rows[(1, "contact")]["n"] == 1 and rows[(1, "flight")]["n"] == T - 1
    assert rows[(5, "contact")]["n"] == 5 and rows[(5, "flight")]["n"] == T - 4 - 5
    for k in (1, 5):
        assert rows[(k, "flight")]["ball_vel"] == pytest.approx(0.0, abs=1e-5)
        assert rows[(k, "contact")]["ball_vel"] > 1.0  # the bounce is missed
