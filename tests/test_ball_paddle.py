"""mbrl/BallPaddle-v0: API checks, bouncing physics, action modes, solvability, planner helpers."""

from __future__ import annotations

import gymnasium as gym
import mujoco
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env as gym_check_env
from stable_baselines3.common.env_checker import check_env as sb3_check_env
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.evaluation import evaluate_policy

import envs  # noqa: F401  - registers mbrl/ ids
from envs.ball_paddle import (
    ACTION_MODES,
    BALL_RADIUS,
    FRAME_SKIP,
    GRAVITY,
    HOME_PADDLE_TOP,
    HOME_QPOS,
    JOINT_ACC_SCALE,
    OPSPACE_ACC_SCALE,
    BallPaddleEnv,
    ball_height,
    reward,
    reward_terms,
    terminated,
)
from envs.ball_paddle_scripted import ScriptedJuggler

ENV_ID = "mbrl/BallPaddle-v0"
DENSE_KEYS = ["reward_height", "reward_distance", "reward_region", "reward_action",
              "reward_bounce", "reward_termination"]

#: Designed restitution e = 0.85 (the pair's damping ratio), so the rebound height ratio e^2.
DESIGNED_RATIO = 0.85**2
#: Tolerance on the mean ratio over drops; measured: 0.721 +- 0.018 over 8 drop heights (single
#: drops vary with the phase of the impact within the 1 ms step), 6 contact steps, <= 5.6 mm deep.
RATIO_TOL = 0.03


def make(mode: str = "torque", **kwargs: object) -> BallPaddleEnv:
    env = gym.make(ENV_ID, action_mode=mode, **kwargs).unwrapped
    assert isinstance(env, BallPaddleEnv)
    return env


@pytest.mark.parametrize("mode", ACTION_MODES)
def test_check_env(mode: str) -> None:
    gym_check_env(gym.make(ENV_ID, action_mode=mode).unwrapped, skip_render_check=True)
    sb3_check_env(gym.make(ENV_ID, action_mode=mode))


def test_registration_and_layout() -> None:
    env = gym.make(ENV_ID)
    assert env.spec is not None and env.spec.max_episode_steps == 500
    base = env.unwrapped
    assert isinstance(base, BallPaddleEnv)
    assert base.model.opt.timestep == 0.001 and base.frame_skip == 20 and base.dt == pytest.approx(0.02)
    assert base.model.opt.integrator == mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    assert env.action_space.shape == (3,) and np.all(env.action_space.low == -1)
    assert np.all(env.action_space.high == 1)
    assert env.observation_space.shape == (21,)
    # the module's constant c equals MuJoCo's forward kinematics at the home pose
    base.data.qpos[:3] = HOME_QPOS
    obs = base._get_obs()
    np.testing.assert_allclose(obs[9:12], HOME_PADDLE_TOP, atol=1e-12)


def test_render_rgb_array() -> None:
    env = gym.make(ENV_ID, render_mode="rgb_array", width=64, height=48)
    env.reset(seed=0)
    try:
        img = env.render()
    except (mujoco.FatalError, RuntimeError) as err:  # no OpenGL (EGL/OSMesa) on this machine
        pytest.skip(f"no headless OpenGL: {err}")
    finally:
        env.close()
    assert isinstance(img, np.ndarray) and img.shape == (48, 64, 3) and img.dtype == np.uint8
    assert img.std() > 0


def _rollout(env: BallPaddleEnv, seed: int, steps: int, policy: str) -> list[tuple]:
    """(obs_before, action, reward, terminated, info, obs_after) per step."""
    obs, _ = env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    juggler = ScriptedJuggler()
    out = []
    for _ in range(steps):
        if policy == "scripted":
            act = juggler.predict(obs)[0]
        else:
            act = rng.uniform(-1.2, 1.2, 3).astype(np.float32)  # also beyond the bounds: clipped
        nxt, r, term, trunc, info = env.step(act)
        out.append((obs, act, r, term, info, nxt))
        obs = nxt
        if term:
            break
    return out


@pytest.mark.parametrize("mode", ACTION_MODES)
@pytest.mark.parametrize("reward_type", ["dense", "sparse"])
def test_reward_terms_sum_exactly(mode: str, reward_type: str) -> None:
    env = make(mode, reward_type=reward_type)
    steps = _rollout(env, 0, 200, "scripted" if mode == "opspace_acc" else "random")
    for _, _, r, _, info, _ in steps:
        keys = [k for k in info if k.startswith("reward_")]
        assert keys == (DENSE_KEYS if reward_type == "dense" else ["reward_sparse"])
        assert sum(info[k] for k in keys) == r
        if reward_type == "sparse":
            assert r in (0.0, 1.0)
    if mode == "opspace_acc" and reward_type == "sparse":
        assert sum(s[2] for s in steps) > 100  # the ball is high for much of a juggled episode


@pytest.mark.parametrize("mode", ACTION_MODES)
def test_same_seed_same_trajectory(mode: str) -> None:
    a = _rollout(make(mode), 5, 60, "random")
    b = _rollout(make(mode), 5, 60, "random")
    assert len(a) == len(b)
    for (o1, _, r1, t1, i1, n1), (o2, _, r2, t2, i2, n2) in zip(a, b):
        assert np.array_equal(o1, o2) and np.array_equal(n1, n2) and r1 == r2 and t1 == t2
        assert i1 == i2
    c = _rollout(make(mode), 6, 60, "random")
    assert not np.array_equal(a[0][0], c[0][0])


@pytest.mark.parametrize("mode", ACTION_MODES)
def test_saved_state_replays_bitwise(mode: str) -> None:
    env = make(mode)
    obs, _ = env.reset(seed=3)
    juggler = ScriptedJuggler()
    rng = np.random.default_rng(0)

    def act(o: np.ndarray) -> np.ndarray:
        if mode == "opspace_acc":
            return juggler.predict(o)[0]
        return 0.05 * rng.standard_normal(3)

    for _ in range(40):  # past the first bounce (so the counter and warmstart are non-trivial)
        obs, *_ = env.step(act(obs))
    saved, saved_obs = env.get_state(), obs.copy()
    assert saved.shape == (env.state_size,)
    actions, ref = [], []
    for _ in range(60):
        a = act(obs)
        obs, r, term, _, info = env.step(a)
        actions.append(a)
        ref.append((obs.copy(), r, term, info))
        if term:
            break
    assert ref[-1][3]["bounces"] >= 1
    end_state = env.get_state()
    for target in (env, make(mode)):  # into the same env and into a fresh instance
        if target is not env:
            target.reset(seed=123)
        restored = target.set_state_vector(saved)
        assert np.array_equal(restored, saved_obs)
        for a, (o_ref, r_ref, t_ref, i_ref) in zip(actions, ref):
            o, r, t, _, i = target.step(a)
            assert np.array_equal(o, o_ref) and r == r_ref and t == t_ref and i == i_ref
        assert np.array_equal(target.get_state(), end_state)
    with pytest.raises(ValueError, match="shape"):
        env.set_state_vector(saved[:-1])


def _hold(obs: np.ndarray) -> np.ndarray:
    """Stiff joint-space PD to the home pose, as normalised joint_acc actions."""
    acc = 400.0 * (np.array(HOME_QPOS) - obs[15:18]) - 40.0 * obs[18:21]
    return np.clip(acc / np.array(JOINT_ACC_SCALE), -1.0, 1.0)


def test_ball_rebounds_with_designed_ratio() -> None:
    """A ball dropped on the held paddle: apex ratio of each rebound, from the ballistic flight."""
    env = make("joint_acc")
    obs, _ = env.reset(seed=0)
    for _ in range(50):
        obs, *_ = env.step(_hold(obs))
    ratios, contact_steps, depth = [], [], 0.0
    for h0 in (0.15, 0.22, 0.30, 0.37, 0.45):
        p = obs[9:12]
        obs = env.place_ball(np.array([p[0], p[1], p[2] + BALL_RADIUS + h0]))
        n, apex = 0, None
        for _ in range(1500):  # physics steps, to resolve the contact
            env.do_simulation(_hold(obs), 1)
            obs = env._get_obs()
            if env._in_contact:
                n += 1
                depth = max(depth, -float(ball_height(obs)))
            elif n and obs[5] > 0:  # first instant of free flight after the bounce
                apex = float(ball_height(obs)) + obs[5] ** 2 / (2 * GRAVITY)
                break
        assert apex is not None, "no rebound"
        ratios.append(apex / h0)
        contact_steps.append(n)
    assert abs(np.mean(ratios) - DESIGNED_RATIO) < RATIO_TOL, ratios
    assert all(abs(r - DESIGNED_RATIO) < 2 * RATIO_TOL for r in ratios), ratios
    assert min(contact_steps) >= 5  # the contact is resolved by several physics steps
    assert depth < 0.01  # and does not let the ball sink in


def test_bounces_are_contact_onsets() -> None:
    """On a held paddle, the counter grows by exactly one per rebound of a dropped ball."""
    env = make("joint_acc")
    obs, _ = env.reset(seed=1)
    obs = env.place_ball(obs[9:12] + np.array([0.0, 0.0, BALL_RADIUS + 0.3]))
    flights, up, counts = 0, False, []
    for _ in range(80):  # 1.6 s: four rebounds, all with flights of more than 0.2 s
        obs, _, _, _, info = env.step(_hold(obs))
        counts.append(info["bounces"])
        if obs[5] > 0.3 and not up:  # rising fast: a new flight began
            flights += 1
        up = obs[5] > 0.3
    assert counts[-1] == flights >= 4
    # with the de-bounce off every onset counts, including the settling ball's tiny hops
    raw = make("joint_acc", min_flight_time=0.0)
    obs, _ = raw.reset(seed=1)
    obs = raw.place_ball(obs[9:12] + np.array([0.0, 0.0, BALL_RADIUS + 0.3]))
    for _ in range(300):
        obs, _, _, _, info = raw.step(_hold(obs))
    assert info["bounces"] > counts[-1]


@pytest.mark.parametrize("mode", ["joint_acc", "opspace_acc"])
def test_acceleration_modes_track(mode: str) -> None:
    """Realised accelerations over each control step equal the commanded ones (ball far away)."""
    env = make(mode)
    obs, _ = env.reset(seed=0)
    obs = env.place_ball(np.array([-1.0, -1.0, BALL_RADIUS]))  # on the floor, away from the arm
    rng = np.random.default_rng(0)
    joint = mode == "joint_acc"
    scale = np.array(JOINT_ACC_SCALE if joint else OPSPACE_ACC_SCALE)
    vel = slice(18, 21) if joint else slice(12, 15)
    pos = slice(15, 18) if joint else slice(9, 12)
    cmd, real = [], []
    for k in range(250):
        if k % 25 == 0:  # a new target every 0.5 s, inside the workspace
            if joint:
                target = np.array(HOME_QPOS) + rng.uniform(-1, 1, 3) * [0.5, 0.4, 0.1]
            else:
                target = np.array(HOME_PADDLE_TOP) + rng.uniform(-1, 1, 3) * 0.1
        a = np.clip((100.0 * (target - obs[pos]) - 20.0 * obs[vel]) / scale, -1, 1)
        nxt, _, _, _, info = env.step(a)
        assert info["saturated"] == 0
        cmd.append(a * scale)
        real.append((nxt[vel] - obs[vel]) / env.dt)
        obs = nxt
    cmd_arr, real_arr = np.array(cmd), np.array(real)
    rel = np.sqrt(((real_arr - cmd_arr) ** 2).mean(0)) / np.sqrt((cmd_arr**2).mean(0))
    assert np.all(rel < 0.01), rel
    assert np.sqrt((cmd_arr**2).mean(0)).min() > 0.5  # the commands were not trivially small


def test_torque_mode_drives_motors() -> None:
    env = make("torque")
    env.reset(seed=0)
    env.step(np.array([0.5, -0.25, 2.0]))
    np.testing.assert_array_equal(env.data.ctrl, [0.5, -0.25, 1.0])  # clipped to the motor range
    np.testing.assert_array_equal(env.data.qfrc_actuator[:3], [20.0, -5.0, 60.0])  # gears 40, 20, 60


def _episode(env: gym.Env, seed: int, policy: ScriptedJuggler | None) -> tuple[int, int, float]:
    """(length, bounces, return) of one episode; a random policy when ``policy`` is None."""
    obs, _ = env.reset(seed=seed)
    env.action_space.seed(seed)
    total, length, info = 0.0, 0, {"bounces": 0}
    while True:
        act = env.action_space.sample() if policy is None else policy.predict(obs)[0]
        obs, r, term, trunc, info = env.step(act)
        total += float(r)
        length += 1
        if term or trunc:
            return length, int(info["bounces"]), total


def test_scripted_controller_juggles() -> None:
    """>= 9 of 10 seeds alive for the whole episode with >= 15 bounces, mean dense return > 400.

    Measured: 10/10 alive for 500 steps, 20 bounces each (the most at a 0.3 m apex: 0.5 s per
    flight), apex 0.300 +- 0.013 m, dense returns 578-586.
    """
    env = gym.make(ENV_ID, action_mode="opspace_acc")
    results = [_episode(env, s, ScriptedJuggler()) for s in range(10)]
    good = [(n, b, ret) for n, b, ret in results if n == 500 and b >= 15]
    assert len(good) >= 9, results
    assert np.mean([ret for _, _, ret in results]) > 400, results


def test_scripted_controller_with_evaluate_policy() -> None:
    venv = make_vec_env(ENV_ID, n_envs=2, seed=10, env_kwargs={"action_mode": "opspace_acc"})
    rets, lens = evaluate_policy(ScriptedJuggler(), venv, n_eval_episodes=2, return_episode_rewards=True)
    assert lens == [500, 500] and min(rets) > 400


@pytest.mark.parametrize("mode, tol", [("opspace_acc", 1e-3), ("joint_acc", 1e-2), ("torque", 3e-2)])
def test_paddle_acceleration_action_realises_the_acceleration(mode: str, tol: float) -> None:
    """The mode's action for a paddle acceleration gives that acceleration over the control step
    (measured from the observed paddle velocities, not from the conversion): relative errors
    measured 2e-4 (opspace_acc), 3e-3 (joint_acc: the joint acceleration is held while J turns),
    1e-2 (torque: the torque is held)."""
    env = gym.make(ENV_ID, action_mode=mode, acc_damping=2.0 if mode != "torque" else 0.0).unwrapped
    obs, _ = env.reset(seed=0)
    for xacc in ([5.0, -3.0, 8.0], [-10.0, 6.0, -5.0], [0.0, 0.0, 20.0]):
        want = np.array(xacc)
        action = env.paddle_acceleration_action(obs, want)
        assert action.shape == (3,) and action.dtype == np.float32 and np.all(np.abs(action) < 1)
        nobs, *_ = env.step(action)
        realised = (nobs[12:15] - obs[12:15]) / (FRAME_SKIP * env.model.opt.timestep)
        assert np.linalg.norm(realised - want) < tol * np.linalg.norm(want), (realised, want)
        obs = nobs
    with pytest.raises(ValueError, match="need obs"):
        env.paddle_acceleration_action(obs[:20], want)
    with pytest.raises(ValueError, match="non-finite"):
        env.paddle_acceleration_action(obs, np.array([np.nan, 0.0, 0.0]))


@pytest.mark.parametrize("mode", ["torque", "joint_acc"])
def test_scripted_controller_juggles_in_every_mode_through_the_env(mode: str) -> None:
    """Given the env, the juggler acts in its mode. Measured (seeds 0-2): 500 steps and 20 bounces
    in each, returns 581-586 (torque) and 581-582 (joint_acc), as in ``opspace_acc``."""
    env = gym.make(ENV_ID, action_mode=mode)
    for seed in range(2):
        length, bounces, ret = _episode(env, seed, ScriptedJuggler(env=env))
        assert length == 500 and bounces >= 15 and ret > 400, (length, bounces, ret)
    with pytest.raises(ValueError, match="only in mbrl/BallPaddle-v0"):
        ScriptedJuggler(env=gym.make("Pendulum-v1"))


@pytest.mark.parametrize("mode", ACTION_MODES)
def test_random_policy_fails(mode: str) -> None:
    """Measured (seeds 0-9): 0-0.2 bounces on average, mean returns -0.7 to 1.8, 10-40 steps."""
    env = gym.make(ENV_ID, action_mode=mode)
    results = [_episode(env, s, None) for s in range(10)]
    assert np.mean([b for _, b, _ in results]) < 2
    assert np.mean([ret for _, _, ret in results]) < 50
    assert max(n for n, _, _ in results) < 500


def test_bad_input() -> None:
    env = make("torque")
    env.reset(seed=0)
    with pytest.raises(ValueError, match="shape"):
        env.step(np.zeros(2))
    with pytest.raises(ValueError, match="shape"):
        env.step(np.zeros((1, 3)))
    with pytest.raises(ValueError, match="finite"):
        env.step(np.array([0.0, np.nan, 0.0]))
    with pytest.raises(ValueError, match="finite"):
        env.step(np.array([np.inf, 0.0, 0.0]))
    with pytest.raises(ValueError, match="numeric"):
        env.step("up")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="torque, joint_acc, opspace_acc"):
        gym.make(ENV_ID, action_mode="velocity")
    with pytest.raises(ValueError, match="dense, sparse"):
        BallPaddleEnv(reward_type="shaped")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="height_weight"):
        BallPaddleEnv(height_weight=-1.0)
    with pytest.raises(ValueError, match="render_mode"):
        BallPaddleEnv(render_mode="human")


@pytest.mark.parametrize("reward_type", ["dense", "sparse"])
def test_batched_reward_matches_env(reward_type: str) -> None:
    """The torch functions on a real rollout's observations equal the env's terms and flags."""
    env = make("opspace_acc", reward_type=reward_type)
    steps = _rollout(env, 2, 500, "scripted") + _rollout(env, 4, 500, "random")
    obs = torch.tensor(np.array([s[0] for s in steps]))
    act = torch.tensor(np.array([s[1] for s in steps]), dtype=torch.float64)
    nxt = torch.tensor(np.array([s[5] for s in steps]))
    terms = reward_terms(obs, act, env.reward_params, reward_type)  # type: ignore[arg-type]
    for key, value in terms.items():
        expect = torch.tensor([s[4][key] for s in steps], dtype=torch.float64)
        assert value.shape == (len(steps),) and value.dtype == torch.float64
        torch.testing.assert_close(value, expect, rtol=1e-12, atol=1e-12)
    total = reward(obs, act, env.reward_params, reward_type)  # type: ignore[arg-type]
    env_r = torch.tensor([s[2] for s in steps], dtype=torch.float64)
    done = terminated(nxt)
    assert done.tolist() == [s[3] for s in steps] and done[-1]  # the random episode ends terminal
    if reward_type == "dense":
        p = env.reward_params
        bounces = torch.tensor([s[4]["bounces_step"] for s in steps], dtype=torch.float64)
        total = total + p.bounce_weight * bounces - p.termination_weight * done.double()
        assert float((terms["reward_height"] > 0).double().mean()) > 0.5  # a non-trivial check
    torch.testing.assert_close(total, env_r, rtol=1e-12, atol=1e-12)
    # batched over any leading dims and differentiable
    o = obs[:24].reshape(2, 3, 4, 21).clone().requires_grad_(True)
    r = reward(o, act[:24].reshape(2, 3, 4, 3), env.reward_params, reward_type)  # type: ignore[arg-type]
    assert r.shape == (2, 3, 4)
    r.sum().backward()
    assert o.grad is not None and torch.isfinite(o.grad).all()
    assert terminated(torch.full((5, 21), float("nan"))).all()
    # one non-finite entry anywhere makes a row terminal, in torch and NumPy alike
    for bad in (float("nan"), float("inf"), -float("inf")):
        x = obs[:1].detach().repeat(21, 1)  # 21 copies of a non-terminal start
        assert not terminated(x).any()
        x[torch.arange(21), torch.arange(21)] = bad  # row i: entry i non-finite
        assert terminated(x).all()
        assert np.array_equal(terminated(x.numpy()), terminated(x).numpy())
