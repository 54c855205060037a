"""LQR against independent references: the stacked KKT system, scipy's DARE, and the real LQ env."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import scipy.linalg
import torch

import envs  # registers mbrl/ ids
from mbrl_agents.control.lqr import (
    InfiniteLQRResult,
    LQRResult,
    finite_horizon_lqr,
    infinite_horizon_lqr,
    lqr_rollout,
)

ENV_ID = "mbrl/LinearQuadratic-v0"
Problem = dict[str, Any]


# ----------------------------------------------------------------------------------------------
# references in plain numpy


def _random_problem(seed: int, n: int = 3, m: int = 2, T: int = 6, batch: tuple[int, ...] = ()) -> Problem:
    """A random, strictly convex, time-varying affine LQ problem in float64 numpy arrays.

    The joint stage cost ``[[Q, N], [N', R]]`` is a random PSD matrix plus ``0.1 I`` on the R block,
    ``Qf`` is random PSD: the stacked QP is strictly convex.
    """
    rng = np.random.default_rng(seed)
    G = rng.standard_normal((*batch, T, n + m, n + m))
    W = G @ np.swapaxes(G, -1, -2) / (n + m)
    W[..., n:, n:] += 0.1 * np.eye(m)
    F = rng.standard_normal((*batch, n, n))
    return dict(
        A=np.eye(n) + 0.3 * rng.standard_normal((*batch, T, n, n)),
        B=rng.standard_normal((*batch, T, n, m)),
        c=rng.standard_normal((*batch, T, n)),
        Q=W[..., :n, :n].copy(),
        R=W[..., n:, n:].copy(),
        N=W[..., :n, n:].copy(),
        q=rng.standard_normal((*batch, T, n)),
        r=rng.standard_normal((*batch, T, m)),
        Qf=F @ np.swapaxes(F, -1, -2) / n,
        x0=rng.standard_normal((*batch, n)),
    )


def _solver_args(pb: Problem) -> Problem:
    return {key: pb[key] for key in ("A", "B", "Q", "R", "c", "Qf", "q", "r", "N")}


def _kkt_solution(pb: Problem, x0: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """Solves the whole problem as one equality-constrained QP through its KKT linear system.

    Decision variables ``z = [x_1, ..., x_T, u_0, ..., u_{T-1}]``, objective ``z'Hz + 2g'z + const``,
    constraints ``x_{t+1} - A_t x_t - B_t u_t = c_t`` (``x_0`` given). Returns ``X (T+1, n)``,
    ``U (T, m)`` and the optimal cost.
    """
    A, B, c, Q, R, N, q, r, Qf = (pb[key] for key in ("A", "B", "c", "Q", "R", "N", "q", "r", "Qf"))
    T, n, m = B.shape
    nz = T * (n + m)

    def xi(t: int) -> slice:  # x_t, t >= 1
        return slice((t - 1) * n, t * n)

    def ui(t: int) -> slice:
        return slice(T * n + t * m, T * n + (t + 1) * m)

    H, g = np.zeros((nz, nz)), np.zeros(nz)
    const = x0 @ Q[0] @ x0 + 2 * q[0] @ x0
    for t in range(T):
        H[ui(t), ui(t)] += R[t]
        g[ui(t)] += r[t]
        if t == 0:
            g[ui(0)] += N[0].T @ x0
        else:
            H[xi(t), xi(t)] += Q[t]
            H[xi(t), ui(t)] += N[t]
            H[ui(t), xi(t)] += N[t].T
            g[xi(t)] += q[t]
    H[xi(T), xi(T)] += Qf
    E, e = np.zeros((T * n, nz)), np.zeros(T * n)
    for t in range(T):
        rows = slice(t * n, (t + 1) * n)
        E[rows, xi(t + 1)] = np.eye(n)
        E[rows, ui(t)] = -B[t]
        if t == 0:
            e[rows] = A[0] @ x0 + c[0]
        else:
            E[rows, xi(t)] = -A[t]
            e[rows] = c[t]
    kkt = np.block([[2 * H, E.T], [E, np.zeros((T * n, T * n))]])
    z = np.linalg.solve(kkt, np.concatenate([-2 * g, e]))[:nz]
    X = np.vstack([x0, z[: T * n].reshape(T, n)])
    U = z[T * n :].reshape(T, m)
    return X, U, float(z @ H @ z + 2 * g @ z + const)


def _direct_cost(pb: Problem, X: np.ndarray, U: np.ndarray) -> float:
    """The objective of a trajectory, summed step by step."""
    total = 0.0
    for t, u in enumerate(U):
        x = X[t]
        total += x @ pb["Q"][t] @ x + u @ pb["R"][t] @ u + 2 * x @ pb["N"][t] @ u
        total += 2 * pb["q"][t] @ x + 2 * pb["r"][t] @ u
    return float(total + X[-1] @ pb["Qf"] @ X[-1])


def _value(res: LQRResult, t: int, x: np.ndarray) -> float:
    P, p, s = (v.numpy() for v in (res.P[t], res.p[t], res.s[t]))
    return float(x @ P @ x + 2 * p @ x + s)


def _tail(pb: Problem, t: int) -> Problem:
    """The same problem started at time ``t``."""
    return {key: (val if key in ("Qf", "x0") else val[t:]) for key, val in pb.items()}


def _rel(a: np.ndarray | float, b: np.ndarray | float) -> float:
    return float(np.linalg.norm(np.asarray(a) - np.asarray(b)) / np.linalg.norm(np.asarray(b)))


def _assert_results_close(a: LQRResult, b: LQRResult, rtol: float = 1e-12) -> None:
    for name, x, y in zip(LQRResult._fields, a, b):
        assert x.shape == y.shape, name
        torch.testing.assert_close(x, y, rtol=rtol, atol=rtol, msg=name)


# ----------------------------------------------------------------------------------------------
# finite horizon against the KKT system


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_matches_kkt_solution_of_stacked_qp(seed: int) -> None:
    pb = _random_problem(seed)
    res = finite_horizon_lqr(**_solver_args(pb), T=6)
    assert isinstance(res, LQRResult)
    assert [tuple(v.shape) for v in res] == [(6, 2, 3), (6, 2), (7, 3, 3), (7, 3), (7,)]
    assert all(v.dtype == torch.float64 for v in res)
    X, U = (v.numpy() for v in lqr_rollout(res, pb["A"], pb["B"], pb["x0"], c=pb["c"]))
    X_ref, U_ref, cost_ref = _kkt_solution(pb, pb["x0"])
    assert _rel(U, U_ref) < 1e-8
    assert _rel(X, X_ref) < 1e-8
    assert _rel(_value(res, 0, pb["x0"]), cost_ref) < 1e-8
    assert _rel(_direct_cost(pb, X, U), cost_ref) < 1e-8
    # the whole cost-to-go: V_t at random states equals the optimum of the tail problem
    rng = np.random.default_rng(100 + seed)
    for t in range(6):
        for x in rng.standard_normal((2, 3)):
            assert _rel(_value(res, t, x), _kkt_solution(_tail(pb, t), x)[2]) < 1e-8
    np.testing.assert_allclose(res.P[6].numpy(), pb["Qf"], rtol=0, atol=1e-15)
    assert torch.all(res.p[6] == 0) and res.s[6] == 0


def test_optimum_is_a_minimum_and_policy_is_closed_loop() -> None:
    pb = _random_problem(3)
    res = finite_horizon_lqr(**_solver_args(pb), T=6)
    X, U = (v.numpy() for v in lqr_rollout(res, pb["A"], pb["B"], pb["x0"], c=pb["c"]))
    best = _direct_cost(pb, X, U)
    rng = np.random.default_rng(0)
    for _ in range(10):  # perturbed open-loop controls: re-simulate, the cost must rise
        U2 = U + 1e-3 * rng.standard_normal(U.shape)
        X2 = [pb["x0"]]
        for t in range(6):
            X2.append(pb["A"][t] @ X2[-1] + pb["B"][t] @ U2[t] + pb["c"][t])
        assert _direct_cost(pb, np.array(X2), U2) > best
    # from any state at any time, the feedback law is the tail problem's first optimal control
    x = rng.standard_normal(3)
    u = res.K[2].numpy() @ x + res.k[2].numpy()
    assert _rel(u, _kkt_solution(_tail(pb, 2), x)[1][0]) < 1e-8


def test_no_optional_terms_equals_explicit_zeros() -> None:
    pb = _random_problem(4)
    A, B, Q, R = pb["A"], pb["B"], pb["Q"], pb["R"]
    res = finite_horizon_lqr(A, B, Q, R, 6)
    zeros = finite_horizon_lqr(
        A, B, Q, R, 6, c=np.zeros(3), Qf=np.zeros((3, 3)), q=np.zeros(3), r=np.zeros(2), N=np.zeros((3, 2))
    )
    _assert_results_close(res, zeros, rtol=0)
    assert torch.all(res.k == 0) and torch.all(res.p == 0) and torch.all(res.s == 0)


# ----------------------------------------------------------------------------------------------
# shapes: batches, broadcasting, time invariance


def test_batch_equals_per_problem_calls() -> None:
    pb = _random_problem(5, batch=(4,))
    res = finite_horizon_lqr(**_solver_args(pb), T=6)
    assert res.K.shape == (4, 6, 2, 3) and res.P.shape == (4, 7, 3, 3) and res.s.shape == (4, 7)
    X, U = lqr_rollout(res, pb["A"], pb["B"], pb["x0"], c=pb["c"])
    assert X.shape == (4, 7, 3) and U.shape == (4, 6, 2)
    for i in range(4):
        one = {key: val[i] for key, val in pb.items()}
        res_i = finite_horizon_lqr(**_solver_args(one), T=6)
        _assert_results_close(LQRResult(*(v[i] for v in res)), res_i)
        X_i, U_i = lqr_rollout(res_i, one["A"], one["B"], one["x0"], c=one["c"])
        torch.testing.assert_close(X[i], X_i, rtol=1e-12, atol=1e-12)
        torch.testing.assert_close(U[i], U_i, rtol=1e-12, atol=1e-12)


def test_batched_dynamics_with_shared_costs_broadcast() -> None:
    pb = _random_problem(6)
    A_batch = np.eye(3) + 0.3 * np.random.default_rng(1).standard_normal((4, 6, 3, 3))
    shared = dict(Q=pb["Q"][0], R=pb["R"][0], Qf=pb["Qf"], N=pb["N"][0], q=pb["q"], r=pb["r"][0])
    res = finite_horizon_lqr(A_batch, pb["B"], T=6, c=pb["c"], **shared)
    assert res.K.shape == (4, 6, 2, 3)
    for i in range(4):
        _assert_results_close(
            LQRResult(*(v[i] for v in res)), finite_horizon_lqr(A_batch[i], pb["B"], T=6, c=pb["c"], **shared)
        )
    # two batch dims from different arguments: A (2, 1, T, n, n), B (3, 1, n, m) -> (2, 3)
    A2, B2 = A_batch[:2, None], np.random.default_rng(2).standard_normal((3, 1, 3, 2))
    res2 = finite_horizon_lqr(A2, B2, T=6, **shared)
    assert res2.K.shape == (2, 3, 6, 2, 3) and res2.s.shape == (2, 3, 7)
    _assert_results_close(
        LQRResult(*(v[1, 2] for v in res2)), finite_horizon_lqr(A_batch[1], B2[2, 0], T=6, **shared)
    )
    X, U = lqr_rollout(res2, A2, B2, np.zeros(3))
    assert X.shape == (2, 3, 7, 3) and U.shape == (2, 3, 6, 2)


def test_time_invariant_equals_repeated() -> None:
    pb = _random_problem(7, T=1)
    inv = {key: val[0] for key, val in _solver_args(pb).items() if key != "Qf"} | {"Qf": pb["Qf"]}
    rep = {key: (val if key == "Qf" else np.repeat(val[None], 5, axis=0)) for key, val in inv.items()}
    one = {key: (val if key == "Qf" else val[None]) for key, val in inv.items()}  # time dim of size 1
    res = finite_horizon_lqr(**inv, T=5)
    _assert_results_close(res, finite_horizon_lqr(**rep, T=5))
    _assert_results_close(res, finite_horizon_lqr(**one, T=5))
    x0 = pb["x0"]
    for X, Y in zip(lqr_rollout(res, inv["A"], inv["B"], x0, inv["c"]),
                    lqr_rollout(res, rep["A"], rep["B"], x0, rep["c"])):
        torch.testing.assert_close(X, Y, rtol=1e-12, atol=1e-12)


def test_accepts_torch_and_numpy_alike() -> None:
    pb = _random_problem(8)
    args = _solver_args(pb)
    res_np = finite_horizon_lqr(**args, T=6)
    res_t = finite_horizon_lqr(**{key: torch.from_numpy(val) for key, val in args.items()}, T=6)
    _assert_results_close(res_np, res_t, rtol=0)


# ----------------------------------------------------------------------------------------------
# infinite horizon


def _stabilisable_system(seed: int, n: int = 3, m: int = 2) -> tuple[np.ndarray, ...]:
    rng = np.random.default_rng(seed)
    A = rng.standard_normal((n, n))
    A *= 1.2 / np.max(np.abs(np.linalg.eigvals(A)))  # open-loop unstable
    B = rng.standard_normal((n, m))
    Q, R = np.eye(n), np.eye(m)
    N = 0.1 * rng.standard_normal((n, m))
    return A, B, Q, R, N


@pytest.mark.parametrize("with_cross", [False, True])
def test_infinite_horizon_matches_scipy_dare(with_cross: bool) -> None:
    A, B, Q, R, N = _stabilisable_system(0)
    S = N if with_cross else np.zeros_like(N)
    res = infinite_horizon_lqr(A, B, Q, R, N if with_cross else None)
    assert isinstance(res, InfiniteLQRResult)
    assert res.K.shape == (2, 3) and res.P.shape == (3, 3) and res.K.dtype == torch.float64
    P_ref = scipy.linalg.solve_discrete_are(A, B, Q, R, s=S if with_cross else None)
    np.testing.assert_allclose(res.P.numpy(), P_ref, rtol=1e-10, atol=1e-12)
    K = res.K.numpy()
    # K is minus the textbook gain (R + B'PB)^{-1}(B'PA + S')
    np.testing.assert_allclose(K, -np.linalg.solve(R + B.T @ P_ref @ B, B.T @ P_ref @ A + S.T), rtol=1e-10)
    assert np.max(np.abs(np.linalg.eigvals(A + B @ K))) < 1  # stabilising
    # V(x0) = x0'Px0 is the cost of running u = Kx forever
    x, total = np.array([1.0, -0.5, 0.3]), 0.0
    v0 = x @ P_ref @ x
    for _ in range(2000):
        u = K @ x
        total += x @ Q @ x + u @ R @ u + 2 * x @ S @ u
        x = A @ x + B @ u
    assert total == pytest.approx(v0, rel=1e-10)


def test_finite_horizon_gain_converges_to_infinite_horizon() -> None:
    A, B, Q, R, N = _stabilisable_system(1)
    K_inf = infinite_horizon_lqr(A, B, Q, R, N).K
    P_inf = infinite_horizon_lqr(A, B, Q, R, N).P
    errors = []
    for T in (5, 10, 20, 50, 200):
        res = finite_horizon_lqr(A, B, Q, R, T, N=N)
        errors.append(float(torch.linalg.norm(res.K[0] - K_inf)))
    assert errors[-1] < 1e-8
    assert all(b < a or b < 1e-12 for a, b in zip(errors, errors[1:])), errors
    # with Qf = P_inf the finite horizon is stationary at the infinite-horizon solution
    res = finite_horizon_lqr(A, B, Q, R, 4, Qf=P_inf, N=N)
    torch.testing.assert_close(res.K, K_inf.expand(4, 2, 3), rtol=1e-9, atol=1e-9)
    torch.testing.assert_close(res.P, P_inf.expand(5, 3, 3), rtol=1e-9, atol=1e-9)


def test_infinite_horizon_follows_torch_dtype() -> None:
    A, B, Q, R, _ = _stabilisable_system(2)
    res = infinite_horizon_lqr(torch.from_numpy(A).float(), B, Q, R)
    assert res.K.dtype == torch.float32 and res.P.dtype == torch.float32
    np.testing.assert_allclose(res.P.numpy(), scipy.linalg.solve_discrete_are(A, B, Q, R), rtol=1e-5)


# ----------------------------------------------------------------------------------------------
# the real env


def test_return_in_env_equals_optimal_value() -> None:
    env = gym.make(ENV_ID)
    assert isinstance(env.unwrapped, envs.LinearQuadraticEnv) and env.spec is not None
    p = env.unwrapped.params
    T = env.spec.max_episode_steps
    assert T == 100
    res = finite_horizon_lqr(p.A, p.B, p.Q, p.R, T, c=p.c)
    K, k = res.K.numpy(), res.k.numpy()
    for seed in range(3):
        x, _ = env.reset(seed=seed)
        v0 = _value(res, 0, x)
        ret, truncated, steps = 0.0, False, 0
        while not truncated:
            x, reward, terminated, truncated, _ = env.step(K[steps] @ x + k[steps])
            ret += float(reward)
            steps += 1
            assert not terminated
        assert steps == T
        assert ret == pytest.approx(-v0, rel=1e-6)


# ----------------------------------------------------------------------------------------------
# dtypes and devices


def test_float32() -> None:
    pb = _random_problem(9)
    res64 = finite_horizon_lqr(**_solver_args(pb), T=6)
    args32 = {key: torch.from_numpy(val).float() for key, val in _solver_args(pb).items()}
    res32 = finite_horizon_lqr(**args32, T=6)
    assert all(v.dtype == torch.float32 for v in res32)
    for name, x32, x64 in zip(LQRResult._fields, res32, res64):
        assert _rel(x32.double().numpy(), x64.numpy()) < 1e-4, name
    X, U = lqr_rollout(res32, args32["A"], args32["B"], torch.from_numpy(pb["x0"]).float(), args32["c"])
    assert X.dtype == U.dtype == torch.float32
    assert _rel(U.double().numpy(), _kkt_solution(pb, pb["x0"])[1]) < 1e-4


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda() -> None:
    pb = _random_problem(10, batch=(2,))
    args = {key: torch.from_numpy(val).cuda() for key, val in _solver_args(pb).items()}
    res = finite_horizon_lqr(**args, T=6)
    assert all(v.is_cuda for v in res)
    _assert_results_close(LQRResult(*(v.cpu() for v in res)), finite_horizon_lqr(**_solver_args(pb), T=6),
                          rtol=1e-10)
    X, U = lqr_rollout(res, args["A"], args["B"], torch.from_numpy(pb["x0"]).cuda(), args["c"])
    assert X.is_cuda and U.is_cuda
    A, B, Q, R, N = _stabilisable_system(0)
    inf = infinite_horizon_lqr(torch.from_numpy(A).cuda(), B, Q, R, N)
    assert inf.K.is_cuda and inf.P.is_cuda


# ----------------------------------------------------------------------------------------------
# bad input


def _base() -> Problem:
    return dict(A=np.eye(3), B=np.ones((3, 2)), Q=np.eye(3), R=np.eye(2), T=4)


@pytest.mark.parametrize(
    "change, match",
    [
        (dict(B=np.ones((4, 2))), r"B must have shape \(n, m\) or \(\.\.\., T or 1, n, m\) with n=3 from A"),
        (dict(A=np.ones((3, 2))), r"A must be square"),
        (dict(Q=np.eye(2)), r"Q must have shape .* with n=3 from A, got \(2, 2\)"),
        (dict(R=np.eye(3)), r"R must have shape .* with m=2 from B, got \(3, 3\)"),
        (dict(N=np.ones((2, 3))), r"N must have shape .* with n=3 from A, m=2 from B"),
        (dict(c=np.ones(2)), r"c must have shape \(n,\)"),
        (dict(q=np.ones((4, 2))), r"q must have shape"),
        (dict(r=np.ones(3)), r"r must have shape \(m,\)"),
        (dict(Qf=np.eye(2)), r"Qf must have shape \(n, n\) or \(\.\.\., n, n\)"),
        (dict(A=np.tile(np.eye(3), (5, 1, 1))), r"A has a time dimension \(dim -3\) of size 5, expected T=4"),
        (dict(c=np.ones((3, 3))), r"c has a time dimension \(dim -2\) of size 3, expected T=4"),
        (dict(A=np.tile(np.eye(3), (2, 4, 1, 1)), B=np.ones((3, 4, 3, 2))), r"batch dims do not broadcast"),
        (dict(A=np.diag([1.0, np.nan, 1.0])), r"A must be finite"),
        (dict(c=np.array([0.0, np.inf, 0.0])), r"c must be finite"),
        (dict(R=-np.eye(2)), r"R is not positive definite"),
        (dict(R=np.tile(np.eye(2), (4, 1, 1)) * np.array([1, 1, -1, 1])[:, None, None]),
         r"R is not positive definite.*R\[2\]"),
        (dict(R=np.array([[1.0, 0.5], [0.0, 1.0]])), r"R must be symmetric"),
        (dict(Q=np.triu(np.ones((3, 3)))), r"Q must be symmetric"),
        (dict(T=0), r"T must be >= 1"),
        (dict(T=2.5), r"T must be an int"),
        (dict(Qf=-10 * np.eye(3)), r"H_uu .* not positive definite at step t=3.*R must be positive definite"),
    ],
)
def test_bad_finite_horizon_input_raises(change: Problem, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        finite_horizon_lqr(**(_base() | change))


def test_bad_rollout_input_raises() -> None:
    res = finite_horizon_lqr(**_base())
    with pytest.raises(ValueError, match=r"x0 must have shape \(\.\.\., n\) with n=3"):
        lqr_rollout(res, np.eye(3), np.ones((3, 2)), np.zeros(2))
    with pytest.raises(ValueError, match=r"B must have shape .* with n=3, m=2 from result.K"):
        lqr_rollout(res, np.eye(3), np.ones((3, 1)), np.zeros(3))
    with pytest.raises(ValueError, match=r"A has a time dimension"):
        lqr_rollout(res, np.tile(np.eye(3), (3, 1, 1)), np.ones((3, 2)), np.zeros(3))


@pytest.mark.parametrize(
    "args, match",
    [
        ((np.diag([2.0, 0.5]), np.array([[0.0], [1.0]]), np.eye(2), np.eye(1)),
         r"stabilisable.*Failed to find a finite solution"),
        ((np.eye(2), np.ones((2, 1)), np.eye(2), -np.eye(1)), r"R is not positive definite"),
        ((np.eye(2), np.ones((3, 1)), np.eye(2), np.eye(1)), r"B must have shape \(n, m\) with n=2 from A"),
        ((np.eye(2), np.ones((2, 1)), np.eye(2), np.eye(1), np.ones((1, 2))), r"N must have shape"),
        ((np.array([[np.inf, 0.0], [0.0, 1.0]]), np.ones((2, 1)), np.eye(2), np.eye(1)), r"A must be finite"),
    ],
)
def test_bad_infinite_horizon_input_raises(args: tuple[np.ndarray, ...], match: str) -> None:
    with pytest.raises(ValueError, match=match):
        infinite_horizon_lqr(*args)
