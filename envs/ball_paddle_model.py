"""The ball of ``mbrl/BallPaddle-v0`` as known physics: flight, contacts with the paddle, and their
identified restitution, duration and friction -- the structure a learned arm model completes.

The ensemble learns the arm (observation dims 9-20: the paddle top's position and velocity and the
joints; a 2.7 g ball does not move a 3.9 kg arm) and :class:`BallPaddleStructure` predicts the ball
(dims 0-8) from it:

- **Flight**: MuJoCo's semi-implicit Euler over the ``FRAME_SKIP`` physics steps of ``h`` = 1 ms,
  which is exact for the free ball (no air, no damping): after ``k`` steps ``p + k h v - g h^2
  k (k + 1) / 2 z`` and ``v - k h g z``; the spin stays.
- **The paddle within a step**: the cubic Hermite path between its position and velocity now and
  those the arm model predicts for the end of the step.
- **Contact**: from where the ball's underside crosses the paddle's top face while over it
  (horizontally within :data:`~envs.ball_paddle.PADDLE_RADIUS`; the crossing time interpolated
  between physics steps), or from the start of a step that began inside a contact. The normal
  motion relative to the paddle is a damped spring, ``delta = e^(-sigma t) (delta_0 cos w t +
  B sin w t)`` with ``w = pi / contact_time`` and ``sigma = -ln(e) / contact_time`` (so a whole
  contact reverses the approach speed with restitution ``e``), followed to its exit or to the end
  of the step: a contact may straddle two steps, as MuJoCo's 6-7 ms ones often do. At the onset an
  impulse along the paddle removes the share ``kappa`` of the contact point's slip ``v_xy + (omega
  x (-R z))_xy`` (``kappa`` = 2/5 ends in rolling for a hollow sphere, whose ``I = 2/3 m R^2``),
  and its torque changes the spin by ``3 / (2 R) (dv_y, -dv_x, 0)``. After the exit the ball flies
  for the rest of the step.

MuJoCo has no restitution coefficient (the bounce is the contact pair's spring-damper, and the
paddle gives way a little), so :meth:`BallPaddleStructure.fit` identifies ``e``, the contact time
and ``kappa`` by least squares on the contacts in the data (given the true paddle motion), and the
residual spread of the ball dims in flight and at contacts becomes the structure's noise.
"""

from __future__ import annotations

import math
import os
import warnings
from typing import Any

import torch
from torch import Tensor

from envs.ball_paddle import BALL_RADIUS, FALL_DEPTH, FRAME_SKIP, GRAVITY, OBS_DIM, PADDLE_RADIUS
from mbrl_agents.models.data import Transitions

#: Physics step of the env (s).
PHYSICS_STEP = 0.001
#: The structure keeps its parameters until it has seen this many contacts.
MIN_CONTACTS = 5
#: Grids (start, end, points) searched for the restitution, the contact time (s) and the removed
#: share of slip.
RESTITUTION_GRID = (0.5, 1.0, 51)
CONTACT_TIME_GRID = (0.003, 0.010, 15)
SLIP_GRID = (0.0, 1.0, 51)
#: Rows whose ball underside is this close to the paddle's plane (m) at the start or the end of a
#: step (in flight) get the contact model, unless the ball is already below the paddle (a terminal
#: state). Within a step the gap is a cubic between those ends; it dips below them by at most
#: ``T |v0 - v1| / 8`` (the paddle's cubic overshoots its chord by that), 2 mm at a velocity change
#: of 0.8 m/s in one step (40 m/s^2, the largest commanded acceleration).
NEAR_GAP = 0.01
#: A recorded env step holds a ball--paddle contact where the ball's vertical velocity changes by
#: more than this (m/s) beyond gravity's change (:func:`contact_in_step`).
CONTACT_JUMP = 0.05
#: Floor of the noise standard deviations.
MIN_NOISE = 1e-6
#: The noise of a contact before any was seen: 5 mm, 0.2 m/s, 5 rad/s per dim.
UNSEEN_CONTACT_NOISE = torch.tensor([0.005] * 3 + [0.2] * 3 + [5.0] * 3, dtype=torch.float64)


class BallPaddleStructure:
    """The ball of ``mbrl/BallPaddle-v0`` (any action mode: it reads only the arm's motion).

    Args:
        obs_dim: must be 21.
        act_dim: must be 3.
        restitution: ``e`` until fitted (0.83 is what the scripted juggler assumes).
        slip_removed: ``kappa`` until fitted.
    """

    learned_dims: tuple[int, ...] = tuple(range(9, OBS_DIM))

    def __init__(self, obs_dim: int = OBS_DIM, act_dim: int = 3, restitution: float = 0.85,
                 contact_time: float = 0.0063, slip_removed: float = 0.4) -> None:
        if (obs_dim, act_dim) != (OBS_DIM, 3):
            raise ValueError(f"the ball_paddle structure is for mbrl/BallPaddle-v0's {OBS_DIM}-D "
                             "observations "
                             f"and 3-D actions, got {obs_dim}-D and {act_dim}-D")
        self.restitution = float(restitution)
        self.contact_time = float(contact_time)
        self.slip_removed = float(slip_removed)
        self.noise_flight = torch.full((9,), MIN_NOISE, dtype=torch.float64)
        self.noise_contact = UNSEEN_CONTACT_NOISE.clone()
        self.contacts_seen = 0
        self._cache: dict[tuple[Any, ...], tuple[Tensor, Tensor, Tensor]] = {}
        # per dtype and device: the noise std's and the identified (e, tc, kappa) as tensors
        self._noise: dict[tuple[Any, ...], tuple[Tensor, Tensor]] = {}
        self._params: dict[tuple[Any, ...], tuple[Tensor, Tensor, Tensor]] = {}

    # ------------------------------------------------------------------ the physics

    def _grid(self, ref: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Per physics step ``k = 0..S``: time ``t_k = k h``, powers ``(4, S+1)`` of it, ``k (k+1) / 2``."""
        key = (ref.dtype, ref.device)
        if key not in self._cache:
            k = torch.arange(FRAME_SKIP + 1, dtype=ref.dtype, device=ref.device)
            t = k * PHYSICS_STEP
            self._cache[key] = (t, torch.stack((torch.ones_like(t), t, t * t, t**3)), k * (k + 1) / 2)
        return self._cache[key]

    def ball_next(self, x: Tensor, paddle_next: Tensor, restitution: Tensor | float | None = None,
                  contact_time: Tensor | float | None = None,
                  slip_removed: Tensor | float | None = None) -> tuple[Tensor, Tensor]:
        """The ball's next state and whether it touched the paddle during the step.

        Args:
            x: ``(..., 21)`` observations.
            paddle_next: ``(..., 6)`` the paddle top's position and velocity at the end of the step.
            restitution: ``e`` (default: the identified one); tensors broadcast against the batch.
            contact_time: how long a contact lasts (s; default: the identified one).
            slip_removed: ``kappa`` (default: the identified one).

        Returns:
            ``ball (..., 9)`` (position, velocity, spin) and ``contact (...)`` booleans.
        """
        e = self.restitution if restitution is None else restitution
        tc = self.contact_time if contact_time is None else contact_time
        kappa = self.slip_removed if slip_removed is None else slip_removed
        if any(isinstance(v, Tensor) for v in (e, tc, kappa)):  # a grid of parameters: every row
            return self._step(x, paddle_next, e, tc, kappa)
        # the planners' case: only rows whose ball comes near the paddle need the contact model --
        # all rows in one compiled kernel where torch.compile works (no gradients, no functorch)
        fused = _compiled() if _plain(x) and _plain(paddle_next) else None
        if fused is not None:
            identified = restitution is None and contact_time is None and slip_removed is None
            params = self._identified(x) if identified else tuple(self._param(v, x) for v in (e, tc, kappa))
            try:
                return fused(x, paddle_next, *params, *self._grid(x), None, None, None)  # type: ignore[no-any-return]
            except Exception as err:  # noqa: BLE001 -- e.g. no C++ compiler: the scripted path instead
                _compile_failed(err)
        free = _free_flight(x, FRAME_SKIP, PHYSICS_STEP, GRAVITY)
        near = _near(x, free, paddle_next, BALL_RADIUS, NEAR_GAP, FALL_DEPTH)
        touch = torch.zeros_like(near)
        if not bool(near.any()):
            return free, touch
        rows = near.nonzero(as_tuple=True)
        ball_near, touch_near = self._step(x[rows], paddle_next[rows], e, tc, kappa)
        return free.index_put(rows, ball_near), touch.index_put(rows, touch_near)

    def _step(self, x: Tensor, paddle_next: Tensor, e: Tensor | float, tc: Tensor | float,
              kappa: Tensor | float) -> tuple[Tensor, Tensor]:
        """:meth:`ball_next` on every row (flight and contacts), in TorchScript (:func:`_contact_step`)."""
        t, powers, drop = self._grid(x)
        return _scripted()(x, paddle_next, self._param(e, x), self._param(tc, x), self._param(kappa, x),
                           t, powers, drop, FRAME_SKIP, PHYSICS_STEP, GRAVITY, BALL_RADIUS, PADDLE_RADIUS)

    @staticmethod
    def _param(v: Tensor | float, ref: Tensor) -> Tensor:
        return torch.as_tensor(v, dtype=ref.dtype, device=ref.device)

    def _identified(self, ref: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """``(e, tc, kappa)`` as 0-dim tensors of ``ref``'s dtype and device (kept while they hold)."""
        values = (self.restitution, self.contact_time, self.slip_removed)
        key = (ref.dtype, ref.device, *values)  # the values too: fit() changes them between its calls
        if key not in self._params:
            self._params.clear()
            self._params[key] = tuple(self._param(v, ref) for v in values)  # type: ignore[assignment]
        return self._params[key]

    def _noise_std(self, ref: Tensor) -> tuple[Tensor, Tensor]:
        """The ball's noise std's ``(9,)`` in flight and at a contact, in ``ref``'s dtype and device."""
        key = (ref.dtype, ref.device)
        if key not in self._noise:
            self._noise[key] = (self.noise_flight.to(ref), self.noise_contact.to(ref))
        return self._noise[key]

    def complete(self, x: Tensor, u: Tensor, learned_next: Tensor) -> tuple[Tensor, Tensor]:
        """The next observation ``(..., 21)`` from the arm's next dims 9-20, and the ball's noise."""
        ball, touch = self.ball_next(x, learned_next[..., 0:6])
        flight, contact = self._noise_std(ball)
        std = torch.where(touch[..., None], contact, flight)
        return (torch.cat((ball, learned_next), dim=-1),
                torch.cat((std, torch.zeros_like(learned_next)), dim=-1))

    def sample(self, x: Tensor, u: Tensor, learned_next: Tensor,
               generator: torch.Generator | None = None) -> Tensor:
        """One draw of the next observation ``(..., 21)``: :meth:`complete`'s mean plus its noise
        (the ball's 9 dims only; the learned dims come as given).

        In the planners' case (no gradients) the noise is added inside the compiled ball step,
        without separate noise and concatenation passes. With :func:`_compiled`'s constants this
        took a PETS decision on BallPaddle (``joint_acc``, shipped settings) from 132 to 123 ms of
        CPU time (medians of three alternating runs of 30 decisions each, one thread, three other
        jobs on the 2 cores; wall time 194 -> 175 ms).
        """
        gdev = generator.device if generator is not None else torch.device("cpu")
        eps = torch.randn((*x.shape[:-1], 9), generator=generator, device=gdev, dtype=x.dtype).to(x.device)
        paddle_next = learned_next[..., 0:6]
        fused = _compiled() if _plain(x) and _plain(learned_next) else None
        if fused is not None:
            try:
                ball, _ = fused(x, paddle_next, *self._identified(x), *self._grid(x), eps,
                                *self._noise_std(x))
                return torch.cat((ball, learned_next), dim=-1)
            except Exception as err:  # noqa: BLE001 -- as in ball_next
                _compile_failed(err)
        mean, std = self.complete(x, u, learned_next)
        return torch.cat((torch.addcmul(mean[..., :9], std[..., :9], eps), learned_next), dim=-1)

    # ------------------------------------------------------------------ identification

    def fit(self, data: Transitions) -> dict[str, float]:
        """Identifies ``e``, the contact time and ``kappa`` on the contacts in ``data``, and the noise.

        ``e`` and the contact time minimise the squared error of the ball's vertical velocity after
        the steps with a contact (a grid search, with the paddle's true motion), ``kappa`` then that
        of its horizontal velocity and spin; with fewer than :data:`MIN_CONTACTS` contacts all keep
        their values.

        Returns:
            ``restitution``, ``contact_time_ms``, ``slip_removed``, ``contacts``, and the ball's
            one-step RMSE (given the true paddle motion) in flight and at contacts:
            ``ball_rmse_{pos,vel}_{flight,contact}``.
        """
        x = data.obs.to(torch.float64)
        nxt = data.next_obs.to(torch.float64)
        target = nxt[:, :9]
        _, touch = self.ball_next(x, nxt[:, 9:15])
        n_touch = int(touch.sum())
        if n_touch >= MIN_CONTACTS:
            xi, pi, ti = x[touch], nxt[touch, 9:15], target[touch]
            es = torch.linspace(*RESTITUTION_GRID, dtype=torch.float64)
            ts = torch.linspace(*CONTACT_TIME_GRID, dtype=torch.float64)
            ee, tt = (v.reshape(-1, 1) for v in torch.meshgrid(es, ts, indexing="ij"))
            G = len(ee)
            ball, _ = self.ball_next(xi.expand(G, *xi.shape), pi.expand(G, *pi.shape), restitution=ee,
                                     contact_time=tt, slip_removed=self.slip_removed)
            best = int((ball[..., 5] - ti[:, 5]).square().mean(-1).argmin())
            self.restitution, self.contact_time = float(ee[best, 0]), float(tt[best, 0])
            ks = torch.linspace(*SLIP_GRID, dtype=torch.float64)[:, None, None]
            ball, _ = self.ball_next(xi.expand(len(ks), *xi.shape), pi.expand(len(ks), *pi.shape),
                                     slip_removed=ks)
            scale = torch.tensor([1.0, 1.0, BALL_RADIUS, BALL_RADIUS], dtype=torch.float64)
            err = (ball[..., [3, 4, 6, 7]] - ti[:, [3, 4, 6, 7]]) * scale
            self.slip_removed = float(ks[err.square().sum(-1).mean(-1).argmin(), 0, 0])
        self.contacts_seen = n_touch
        ball, touch = self.ball_next(x, nxt[:, 9:15])
        res = ball - target
        metrics: dict[str, float] = {"restitution": self.restitution,
                                     "contact_time_ms": 1000 * self.contact_time,
                                     "slip_removed": self.slip_removed, "contacts": float(n_touch)}
        for name, rows in (("flight", ~touch), ("contact", touch)):
            if bool(rows.any()):
                r = res[rows]
                noise = r.std(0, correction=0) if len(r) > 1 else r.abs()[0]
                if name == "flight":
                    self.noise_flight = noise.clamp_min(MIN_NOISE)
                else:
                    self.noise_contact = noise.clamp_min(MIN_NOISE)
                metrics[f"ball_rmse_pos_{name}"] = float(r[:, 0:3].square().mean().sqrt())
                metrics[f"ball_rmse_vel_{name}"] = float(r[:, 3:6].square().mean().sqrt())
        if n_touch == 0:  # nothing seen yet: the prior spread of a contact
            self.noise_contact = torch.maximum(self.noise_flight, UNSEEN_CONTACT_NOISE)
        self._noise.clear()
        return metrics

    def state_dict(self) -> dict[str, Any]:
        """``e``, the contact time, ``kappa``, the noise and the number of contacts seen."""
        return {"restitution": self.restitution, "contact_time": self.contact_time,
                "slip_removed": self.slip_removed,
                "noise_flight": self.noise_flight.clone(), "noise_contact": self.noise_contact.clone(),
                "contacts_seen": self.contacts_seen}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restores :meth:`state_dict`."""
        self.restitution = float(state["restitution"])
        self.contact_time = float(state["contact_time"])
        self.slip_removed = float(state["slip_removed"])
        self.noise_flight = state["noise_flight"].to(torch.float64)
        self.noise_contact = state["noise_contact"].to(torch.float64)
        self.contacts_seen = int(state["contacts_seen"])
        self._noise.clear()



def _free_flight(x: Tensor, S: int, h: float, g: float) -> Tensor:
    """The ball ``(..., 9)`` after ``S`` physics steps of ``h`` s of MuJoCo's semi-implicit Euler
    under gravity ``g`` without a contact: ``p + S h v - g h^2 S (S + 1) / 2 z``, ``v - S h g z``,
    the spin unchanged (scriptable: :func:`_contact_step` calls it)."""
    ball = x[..., 0:9].clone()
    ball[..., 0:3] += S * h * x[..., 3:6]
    ball[..., 2] -= g * h * h * S * (S + 1) / 2
    ball[..., 5] -= g * S * h
    return ball


def _contact_step(x: Tensor, paddle_next: Tensor, e: Tensor, tc: Tensor, kappa: Tensor, t: Tensor,
                  powers: Tensor, drop: Tensor, S: int, h: float, g: float, R: float,
                  radius: float) -> tuple[Tensor, Tensor]:
    """The ball's step on every row: flight, and a contact with the paddle where it reaches it.

    ``e``, ``tc`` and ``kappa`` are tensors that broadcast against the batch (0-dim for one value);
    ``t``, ``powers`` and ``drop`` are :meth:`BallPaddleStructure._grid`; ``S`` physics steps of
    ``h`` s per env step, gravity ``g``, ball radius ``R``, paddle radius ``radius`` (TorchScript
    takes no globals). Compiled on first use, by TorchScript (:func:`_scripted`: identification,
    gradients) or inside :func:`_near_step` by ``torch.compile`` (:func:`_compiled`: the
    planners): in eager mode its ~150 small tensor ops cost more than the arm's ensemble.
    """
    T = S * h
    pb, vb, wb = x[..., 0:3], x[..., 3:6], x[..., 6:9]
    p0, v0 = x[..., 9:12], x[..., 12:15]
    p1, v1 = paddle_next[..., 0:3], paddle_next[..., 3:6]
    # the paddle's cubic p(tau) = c0 + c1 tau + c2 tau^2 + c3 tau^3 through (p0, v0) and (p1, v1)
    c2 = (3 * (p1 - p0) - (2 * v0 + v1) * T) / T**2
    c3 = (2 * (p0 - p1) + (v0 + v1) * T) / T**3
    # the underside's gap to the paddle's plane on the physics-step grid (..., S+1)
    coef_z = torch.stack((pb[..., 2] - R - p0[..., 2], vb[..., 2] - v0[..., 2], -c2[..., 2], -c3[..., 2]),
                         -1)
    gap = coef_z @ powers - g * h * h * drop
    # contact at the start (the last step ended inside it), or from the first crossing of the plane
    cross = (gap[..., 1:] <= 0) & (gap[..., :-1] > 0)
    k = cross.to(x.dtype).argmax(-1)  # the crossing lies in (t_k, t_k+1]
    g0 = torch.gather(gap, -1, k[..., None])[..., 0]
    g1 = torch.gather(gap, -1, (k + 1)[..., None])[..., 0]
    started = gap[..., 0] <= 0
    frac = g0 / (g0 - g1).clamp_min(1e-12)
    t_in = torch.where(started, torch.zeros_like(g0), (k.to(x.dtype) + frac) * h)
    # ... where the ball is over the paddle
    tt = t_in[..., None]
    pp, pv = p0 + tt * (v0 + tt * (c2 + tt * c3)), v0 + tt * (2 * c2 + 3 * tt * c3)
    ball_xy = pb[..., :2] + t_in[..., None] * vb[..., :2]
    over = (ball_xy - pp[..., :2]).square().sum(-1) <= radius * radius
    inside = started & over
    crossed = cross.any(-1) & ~started & over
    touch = inside | crossed
    t_in = torch.where(touch, t_in, torch.full_like(t_in, T))
    # the ball when the contact begins (continuous flight to t_in)
    ball_v = vb.clone()
    ball_v[..., 2] = vb[..., 2] - g * t_in
    rel_v = ball_v - pv
    # onset (not a continuing contact): friction's impulse on the slip of the contact point
    slip = rel_v[..., :2] + torch.stack((-R * wb[..., 1], R * wb[..., 0]), dim=-1)
    dv = torch.where(crossed[..., None], -kappa * slip, torch.zeros_like(slip))
    new_w = wb.clone()
    new_w[..., 0] = wb[..., 0] + 1.5 / R * dv[..., 1]
    new_w[..., 1] = wb[..., 1] - 1.5 / R * dv[..., 0]
    vxy = ball_v[..., :2] + dv
    # the normal motion inside the contact: a damped spring, delta = gap, from (delta_c, v_c)
    delta_c = torch.where(inside, gap[..., 0], torch.zeros_like(g0))
    v_c = rel_v[..., 2]
    wd = math.pi / tc
    sigma = -torch.log(e) / tc
    B = (v_c + sigma * delta_c) / wd
    theta_exit = torch.remainder(torch.atan2(B, delta_c) - 0.5 * math.pi, 2 * math.pi)
    theta_exit = torch.where(theta_exit <= 0, torch.full_like(theta_exit, math.pi), theta_exit)
    dur = torch.minimum(theta_exit / wd, (T - t_in).clamp_min(0.0))  # time in contact within the step
    th = wd * dur
    damp = torch.exp(-sigma * dur)
    cos, sin = torch.cos(th), torch.sin(th)
    delta_end = damp * (delta_c * cos + B * sin)
    vrel_end = damp * ((wd * B - sigma * delta_c) * cos - (sigma * B + wd * delta_c) * sin)
    t_out = t_in + dur
    tt = t_out[..., None]
    qp, qv = p0 + tt * (v0 + tt * (c2 + tt * c3)), v0 + tt * (2 * c2 + 3 * tt * c3)
    # after the contact (if it ends within the step): flight for the rest
    rest = (T - t_out).clamp_min(0.0)
    out_vz = qv[..., 2] + vrel_end
    end_z = qp[..., 2] + R + delta_end + rest * out_vz - 0.5 * g * rest * rest
    end_xy = pb[..., :2] + t_in[..., None] * vb[..., :2] + (T - t_in)[..., None] * vxy
    bounced = torch.cat((end_xy, end_z[..., None], vxy, (out_vz - g * rest)[..., None], new_w), dim=-1)
    return torch.where(touch[..., None], bounced, _free_flight(x, S, h, g)), touch


def _near(x: Tensor, free: Tensor, paddle_next: Tensor, R: float, near_gap: float,
          fall_depth: float) -> Tensor:
    """Rows ``(...)`` whose ball underside comes within ``near_gap`` of the paddle's plane at the
    start or the end of the step in flight (``free``), unless the ball is already below the paddle
    by more than ``fall_depth`` plus its diameter: that ball has ended the episode, it only falls on."""
    gap0 = x[..., 2] - R - x[..., 11]
    gap1 = free[..., 2] - R - paddle_next[..., 2]
    return (torch.minimum(gap0, gap1) < near_gap) & (gap0 > -(fall_depth + 2 * R))


def _near_step(x: Tensor, paddle_next: Tensor, e: Tensor, tc: Tensor, kappa: Tensor, t: Tensor,
               powers: Tensor, drop: Tensor, S: int, h: float, g: float, R: float, radius: float,
               near_gap: float, fall_depth: float) -> tuple[Tensor, Tensor]:
    """:meth:`BallPaddleStructure.ball_next`'s planner path on every row at once: the contact model
    where the ball comes within ``near_gap`` of the paddle (and is not below it by more than
    ``fall_depth`` plus its diameter), free flight elsewhere -- the same numbers as selecting the
    near rows, without the selection (what :func:`_compiled` fuses into one kernel)."""
    free = _free_flight(x, S, h, g)
    near = _near(x, free, paddle_next, R, near_gap, fall_depth)
    ball, touch = _contact_step(x, paddle_next, e, tc, kappa, t, powers, drop, S, h, g, R, radius)
    return torch.where(near[..., None], ball, free), touch & near


def _planner_step(x: Tensor, paddle_next: Tensor, e: Tensor, tc: Tensor, kappa: Tensor, t: Tensor,
                  powers: Tensor, drop: Tensor, eps: Tensor | None, noise_flight: Tensor | None,
                  noise_contact: Tensor | None) -> tuple[Tensor, Tensor]:
    """:func:`_near_step` with the env's constants, and with the noise ``std * eps`` added to the
    ball where ``eps (..., 9)`` is given (``std``: ``noise_contact`` where the ball touched the
    paddle, else ``noise_flight``). The env's constants are globals here, not arguments, so that
    the compiled graph holds them as constants (:func:`_compiled`)."""
    ball, touch = _near_step(x, paddle_next, e, tc, kappa, t, powers, drop, FRAME_SKIP, PHYSICS_STEP, GRAVITY,
                             BALL_RADIUS, PADDLE_RADIUS, NEAR_GAP, FALL_DEPTH)
    if eps is not None and noise_flight is not None and noise_contact is not None:
        ball = ball + torch.where(touch[..., None], noise_contact, noise_flight) * eps
    return ball, touch


#: Set to ``0`` to keep the planners' ball step in TorchScript instead of ``torch.compile``.
COMPILE_ENV = "MBRL_AGENTS_COMPILE"
_COMPILED: list[Any] = []  # [fn] once compiled, [None] where compiling is off or failed
_SCRIPTED: list[Any] = []


def _plain(x: Tensor) -> bool:
    """Whether ``x`` is an ordinary tensor outside autograd (what the compiled kernel is for)."""
    return not (torch.is_grad_enabled() and x.requires_grad) \
        and not torch._C._functorch.is_functorch_wrapped_tensor(x)


def _compiled() -> Any:
    """:func:`_planner_step` under ``torch.compile`` (one fused kernel for its ~170 small ops), or
    None where :data:`COMPILE_ENV` is ``0`` or compiling failed.

    With ``torch.compile``'s automatic dynamic shapes (the first batch shape compiled as is, the
    second one recompiled with symbolic sizes) rather than ``dynamic=True``, which also made every
    Python float a graph input converted to a tensor on each call: on 500 rows 0.17 ms a call
    against 0.30 ms with ``dynamic=True`` and TorchScript's 0.64-0.84 ms (CPU time, one thread,
    three other jobs on the 2 cores)."""
    if not _COMPILED:
        off = os.environ.get(COMPILE_ENV, "1").strip().lower() in ("0", "false", "no", "off")
        _COMPILED.append(None if off else torch.compile(_planner_step))
    return _COMPILED[0]


def _compile_failed(err: Exception) -> None:
    """Falls back to TorchScript for the rest of the process, with one warning."""
    _COMPILED[:] = [None]
    warnings.warn(f"torch.compile failed for the ball's physics ({type(err).__name__}: {err}); "
                  f"using TorchScript instead (set {COMPILE_ENV}=0 to skip the attempt)",
                  RuntimeWarning, stacklevel=3)


def _scripted() -> Any:
    """:func:`_contact_step`, compiled once by TorchScript."""
    if not _SCRIPTED:
        _SCRIPTED.append(torch.jit.script(_contact_step))
    return _SCRIPTED[0]

def contact_in_step(dvz: Any) -> Any:
    """Whether recorded env steps hold a ball--paddle contact, from the change ``dvz (...)`` of
    the ball's vertical velocity (obs dim 5) over each step: it differs from gravity's change by
    more than :data:`CONTACT_JUMP`. Works on NumPy arrays and tensors; returns ``(...)`` bools."""
    return abs(dvz + GRAVITY * FRAME_SKIP * PHYSICS_STEP) > CONTACT_JUMP


__all__ = ["CONTACT_JUMP", "BallPaddleStructure", "contact_in_step"]
