"""Exact moment matching of an SE-ARD GP at a Gaussian input (PILCO, "gp0").

For ``x~ ~ N(mu, Sigma)`` and the GP of :class:`~mbrl_agents.models.gp.GaussianProcess` in its
support form ``mean_a(x) = k_a(x, Z)^T beta_a``, ``var_a(x) = s_a^2 - k_a^T W_a k_a + sn_a^2``, this
computes the exact mean, covariance and input-output covariance of the predictive distribution
``p(y) = int p(y | x~) N(x~ | mu, Sigma) dx~`` (Deisenroth & Rasmussen 2011; Deisenroth's thesis,
sec. 2.3.2). With ``nu_i = z_i - mu`` and ``Lambda_a = diag(l_a^2)``:

* mean: ``m_a = beta_a^T q_a``, ``q_ai = s_a^2 |Sigma Lambda_a^-1 + I|^-1/2
  exp(-1/2 nu_i^T (Sigma + Lambda_a)^-1 nu_i)``;
* input-output covariance: ``Cov[x~, y_a] = Sigma (Sigma + Lambda_a)^-1 sum_i beta_ai q_ai nu_i``;
* covariance: ``C_ab = beta_a^T Q_ab beta_b - m_a m_b + delta_ab (s_a^2 - tr(W_a Q_aa) [+ sn_a^2])``
  with ``Q_ab,ij = k_a(z_i, mu) k_b(z_j, mu) |R|^-1/2 exp(1/2 z_ij^T R^-1 Sigma z_ij)``,
  ``R = Sigma (Lambda_a^-1 + Lambda_b^-1) + I``, ``z_ij = Lambda_a^-1 nu_i + Lambda_b^-1 nu_j``.

Cost: the ``E (E + 1) / 2`` matrices ``Q_ab (M, M)`` (``Q_ba = Q_ab^T``, so only ``a <= b``) are
the only ``O(M^2)`` work. Each is one matrix product of ``(M, D + 2)`` augmented factors and one
in-place ``exp``, reduced at once to ``beta_a^T Q_ab beta_b`` (``a != b``) or
``<beta_a beta_a^T - W_a, Q_aa>`` (``a = b``, the weight matrix precomputed once per posterior),
pair by pair so that each ``Q`` stays in cache; with grad, the same pass also forms the thin
Jacobians ``d s_ab / d factors`` (see :func:`_pair_sums`). Everything else is ``O(E^2 M D)``;
per-posterior constants (inverse length-scales, pair indices, weight matrices) are computed once
and memoised in :attr:`GPPosterior.cache`.

Gradients: w.r.t. ``mu`` and ``Sigma`` (policy learning through a propagated trajectory) one fused
:class:`torch.autograd.Function` with a hand-written reverse pass of the whole computation
(:class:`_MomentMatch`, a few dozen batched ops instead of autograd's graph of ~120 small nodes).
When a hyper-parameter requires grad, the same forward runs under autograd instead, with
analytic backwards only for its two fused pieces (:class:`_PairSums`, :class:`_SPDInverse`).

Shapes: ``D`` inputs, ``E`` outputs, ``M`` support points, ``P = E (E + 1) / 2`` output pairs
(ordered: the ``E`` diagonal pairs ``(a, a)``, then ``a < b`` row by row), leading dims ``...``
batch dims (flattened to ``Bt`` inside). Differentiable w.r.t. ``mu``, ``Sigma`` and the GP's log
hyper-parameters (when they require grad); first derivatives only.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any, Literal, Protocol

import torch
from torch import Tensor
from torch.autograd.function import once_differentiable

if TYPE_CHECKING:  # types only: gp imports this module (GaussianProcess.moment_match), not the reverse
    from mbrl_agents.models.gp import GaussianProcess, GPPosterior


class HasPosterior(Protocol):
    """Anything in the GP's support form (:class:`~mbrl_agents.models.gp.GPPosterior`)."""

    def posterior(self) -> GPPosterior:
        """The support inputs, weights and kernel hyper-parameters."""
        ...


_BUFFER_ELEMENTS = 2**17
"""Size of the ``(chunk, M, M)`` work buffer of :func:`_pair_sums` (1 MiB in float64): the batch is
processed in chunks that fit it, so each ``Q`` stays in the core's cache (L2)."""

PairJacobians = tuple[Tensor, Tensor, Tensor, list[Tensor]]
"""``(JD, JL, JR, q_dense)`` of :func:`_pair_sums` (see there)."""


def _pair_sums(left: Tensor, right: Tensor, dense: Tensor, wl: Tensor, wr: Tensor, jacobians: bool = False,
               keep_q: bool = False) -> tuple[Tensor, PairJacobians | None]:
    """``s_p = sum_ij w_p,ij Q_p,ij`` with ``Q_p = exp(left_p^T right_p)`` for every output pair.

    The factors are stored dim-major (``(K, M)`` per pair, ``K = D + 2``): ``left_p = [zaT_p; u_p;
    1]``, ``right_p = [zb_p; 1; v_p]``. Weights: the first ``E`` pairs (diagonal) use a dense
    ``w_p = dense_p``, symmetric, with ``Q_p`` symmetric too (both factors describe the same
    points, so ``H_p = w_p o Q_p`` is symmetric); the others the rank-1 ``w_p = wl_p wr_p^T``. The
    pairs (and chunks of the batch) run one after the other through one reused ``(chunk, M, M)``
    buffer of at most ``_BUFFER_ELEMENTS`` (unless ``M^2`` alone is larger), which stays in cache:
    nothing of size ``Bt M^2`` is allocated per call (a fresh ``(P, Bt, M, M)`` block costs more in
    first-touch page faults and cache misses than the whole pass).

    Each ``s_p`` is a scalar per batch element, so its gradient is the incoming one times a
    Jacobian, formed here while ``Q_p`` is in cache (``jacobians=True``): ``d s / d zaT = (H zb^T)^T``
    ``d s / d u = H 1``, ``d s / d zb = (H^T zaT^T)^T``, ``d s / d v = H^T 1`` (the constant rows
    need none)::

        dense:   JD_p = [zb_p; 1; zaT_p] H_p                   (E, Bt, 2D + 1, M)
        rank-1:  JL_p = Q_p [wr_p o zb_p; wr_p]^T              (P - E, Bt, M, D + 1)
                 JR_p = [wl_p o zaT_p; wl_p] Q_p               (P - E, Bt, D + 1, M)

    (``H_p x = wl_p o (Q_p (wr_p o x))`` for the rank-1 pairs; ``JL_p[..., D]`` is ``Q_p wr_p``,
    which gives ``s_p`` and ``d s / d wl_p``; ``JR_p[..., D, :]`` gives ``d s / d wr_p``).
    ``keep_q`` also keeps ``Q_p`` of the dense pairs (``d dense_p = sum g_p Q_p``, for
    hyper-parameter gradients).

    Args:
        left: ``(P, Bt, K, M)``.
        right: ``(P, Bt, K, M)``.
        dense: ``(E, M, M)``.
        wl: ``(P - E, M)``.
        wr: ``(P - E, M)``.
        jacobians: also return ``(JD, JL, JR, q_dense)`` (``q_dense``: ``E`` tensors ``(Bt, M,
            M)`` if ``keep_q``, else empty).
        keep_q: see above.

    Returns:
        ``s (P, Bt)`` and the Jacobians (None unless ``jacobians``).
    """
    P, Bt, K, M = left.shape
    D = K - 2
    E = dense.shape[0]
    cb = min(Bt, max(1, _BUFFER_ELEMENTS // (M * M)))  # batch chunk: the buffer stays in cache
    chunks = [slice(b, min(b + cb, Bt)) for b in range(0, Bt, cb)]
    single = len(chunks) == 1
    buf = left.new_empty(cb, M, M)
    lefts, rights = left.transpose(-1, -2).unbind(0), right.unbind(0)
    if not jacobians:
        dense_flat = dense.reshape(E, M * M).unbind(0)
        wrs = wr.unbind(0)
        sd = left.new_empty(E, Bt)  # <dense_p, Q_p>
        y = left.new_empty(P - E, Bt, M)  # Q_p wr_p
        for p in range(P):
            if single:  # the common case: no slicing
                Q = torch.bmm(lefts[p], rights[p], out=buf).exp_()
                if p < E:
                    torch.mv(Q.view(Bt, M * M), dense_flat[p], out=sd[p])
                else:
                    torch.matmul(Q, wrs[p - E], out=y[p - E])
                continue
            for ch in chunks:
                n = ch.stop - ch.start
                Q = torch.bmm(lefts[p][ch], rights[p][ch], out=buf[:n]).exp_()
                if p < E:
                    torch.mv(Q.view(n, M * M), dense_flat[p], out=sd[p, ch])
                else:
                    torch.matmul(Q, wrs[p - E], out=y[p - E, ch])
        return torch.cat((sd, (y * wl[:, None, :]).sum(-1))), None
    zaT, zb = left[..., :D, :], right[..., :D, :]
    ones = left.new_ones(1, 1, 1, 1).expand(E, Bt, 1, M)
    Xd = torch.cat((zb[:E], ones, zaT[:E]), -2).unbind(0)  # (Bt, 2D + 1, M) each
    JD = left.new_empty(E, Bt, 2 * D + 1, M)
    wl4, wr4 = wl[:, None, None, :], wr[:, None, None, :]  # (P - E, 1, 1, M)
    # (Bt, M, D + 1) each, contiguous: Q @ X is faster with a row-major X than with a transposed view
    Xl = torch.cat((wr4 * zb[E:], wr4.expand(-1, Bt, -1, -1)), -2).transpose(-1, -2).contiguous().unbind(0)
    Xr = torch.cat((wl4 * zaT[E:], wl4.expand(-1, Bt, -1, -1)), -2).unbind(0)  # (Bt, D + 1, M)
    JL = left.new_empty(P - E, Bt, M, D + 1)
    JR = left.new_empty(P - E, Bt, D + 1, M)
    denses = dense.unbind(0)
    q_dense = []
    for p in range(P):
        for ch in chunks:
            n = ch.stop - ch.start
            lp, rp, b = (lefts[p], rights[p], buf) if single else (lefts[p][ch], rights[p][ch], buf[:n])
            Q = torch.bmm(lp, rp, out=b).exp_()
            if p < E:
                if keep_q:
                    q_dense.append(Q.clone())
                torch.bmm(Xd[p] if single else Xd[p][ch], Q.mul_(denses[p]),
                          out=JD[p] if single else JD[p, ch])
            else:
                q = p - E
                torch.bmm(Q, Xl[q] if single else Xl[q][ch], out=JL[q] if single else JL[q, ch])
                torch.bmm(Xr[q] if single else Xr[q][ch], Q, out=JR[q] if single else JR[q, ch])
    if keep_q and len(chunks) > 1:  # one (Bt, M, M) tensor per dense pair
        q_dense = [torch.cat(q_dense[i:i + len(chunks)]) for i in range(0, len(q_dense), len(chunks))]
    s = torch.cat((JD[..., D, :].sum(-1), (JL[..., D] * wl[:, None, :]).sum(-1)))
    return s, (JD, JL, JR, q_dense)


def _pair_vjp(grad: Tensor, wl: Tensor, wr: Tensor,
              jac: PairJacobians) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """``d zaT (P, Bt, D, M)``, ``d u (P, Bt, M)``, ``d zb``, ``d v`` of :func:`_pair_sums` for
    ``grad = d s (P, Bt)``."""
    JD, JL, JR, _ = jac
    E, D = JD.shape[0], JR.shape[-2] - 1
    g = grad[..., None, None]  # (P, Bt, 1, 1)
    gd, gl, gr = g[:E], g[E:] * wl[:, None, None, :], g[E:] * wr[:, None, None, :]
    # dense: JD = [H zb; H 1; H zaT] (dim-major), so [d zaT; d u] = JD[:D + 1], [d zb; d v] = [H zaT; H 1]
    d_left = torch.cat((gd * JD[..., :D + 1, :], gl * JL.transpose(-1, -2)))  # (P, Bt, D + 1, M)
    d_right = torch.cat((gd * torch.cat((JD[..., D + 1:, :], JD[..., D:D + 1, :]), -2), gr * JR))
    return d_left[..., :D, :], d_left[..., D, :], d_right[..., :D, :], d_right[..., D, :]


class _PairSums(torch.autograd.Function):
    """:func:`_pair_sums` under autograd, w.r.t. all its tensor arguments (the weights depend on
    the hyper-parameters); backward from the Jacobians formed in the forward."""

    @staticmethod
    def forward(ctx: Any, left: Tensor, right: Tensor, dense: Tensor, wl: Tensor, wr: Tensor) -> Tensor:
        """``s (P, Bt)``; arguments as in :func:`_pair_sums`."""
        s, jac = _pair_sums(left, right, dense, wl, wr, jacobians=True, keep_q=bool(ctx.needs_input_grad[2]))
        ctx.jac = jac
        ctx.save_for_backward(wl, wr)
        return s

    @staticmethod
    @once_differentiable
    def backward(ctx: Any, grad: Tensor) -> tuple[Tensor | None, ...]:
        wl, wr = ctx.saved_tensors
        jac: PairJacobians = ctx.jac
        JD, JL, JR, q_dense = jac
        E, D = JD.shape[0], JR.shape[-2] - 1
        need = ctx.needs_input_grad
        d_left = d_right = d_dense = d_wl = d_wr = None
        if need[0] or need[1]:
            d_zaT, d_u, d_zb, d_v = _pair_vjp(grad, wl, wr, jac)
            zero = torch.zeros_like(d_u)[..., None, :]
            d_left = torch.cat((d_zaT, d_u[..., None, :], zero), -2)  # the constant rows get none
            d_right = torch.cat((d_zb, zero, d_v[..., None, :]), -2)
        if need[2]:
            d_dense = (grad[:E, :, None, None] * torch.stack(q_dense)).sum(1)
        if need[3]:
            d_wl = (grad[E:, :, None] * JL[..., D]).sum(1)
        if need[4]:
            d_wr = (grad[E:, :, None] * JR[..., D, :]).sum(1)
        return d_left, d_right, d_dense, d_wl, d_wr


def _spd_inverse(A: Tensor) -> tuple[Tensor, Tensor]:
    """``A^-1 (..., D, D)`` and ``log|A| / 2 (...)`` of SPD ``A`` from one Cholesky.

    Raises:
        ValueError: if a Cholesky fails (``Sigma`` not positive semi-definite, or not finite).
    """
    L, info = torch.linalg.cholesky_ex(A)
    if bool(info.any()):
        raise ValueError("Sigma is not positive semi-definite (or not finite)")
    return torch.cholesky_inverse(L), torch.diagonal(L, dim1=-2, dim2=-1).log().sum(-1)


def _spd_inverse_vjp(inv: Tensor, g_inv: Tensor, g_hld: Tensor) -> Tensor:
    """``dA = sym(-A^-1 G_inv A^-1 + g_hld A^-1 / 2)`` (symmetrised as for :func:`torch.linalg.cholesky`)."""
    G = torch.addcmul(-(inv @ g_inv @ inv), 0.5 * g_hld[..., None, None], inv)
    return 0.5 * (G + G.transpose(-1, -2))


class _SPDInverse(torch.autograd.Function):
    """:func:`_spd_inverse` with the backward :func:`_spd_inverse_vjp`: two small products instead
    of autograd through the Cholesky, the triangular inverse and the log-diagonal sum."""

    @staticmethod
    def forward(ctx: Any, A: Tensor) -> tuple[Tensor, Tensor]:
        """``A^-1`` and ``log|A| / 2``."""
        inv, hld = _spd_inverse(A)
        ctx.save_for_backward(inv)
        return inv, hld

    @staticmethod
    @once_differentiable
    def backward(ctx: Any, g_inv: Tensor, g_hld: Tensor) -> Tensor:
        (inv,) = ctx.saved_tensors
        return _spd_inverse_vjp(inv, g_inv, g_hld)


def _constants(post: GPPosterior) -> dict[str, Any]:
    """Per-posterior quantities of :func:`moment_match`, memoised in ``post.cache``."""
    c = post.cache.get("moment_match")
    if c is not None:
        return c
    beta, W, ls = post.beta, post.inv_kernel, post.lengthscales
    E, M = beta.shape
    D = ls.shape[1]
    iell = 1.0 / ls  # (E, D): Lambda^-1/2
    prec = iell * iell  # (E, D): Lambda^-1
    off_a, off_b = torch.triu_indices(E, E, offset=1, device=beta.device)
    diag = torch.arange(E, device=beta.device)
    ia, ib = torch.cat((diag, off_a)), torch.cat((diag, off_b))  # (P,): diagonal pairs first
    P = ia.numel()
    pair = torch.empty(E, E, dtype=torch.long, device=beta.device)
    pair[ia, ib] = torch.arange(P, device=beta.device)
    pair[ib, ia] = torch.arange(P, device=beta.device)
    root = (prec[ia] + prec[ib]).sqrt()  # (P, D): (Lambda_a^-1 + Lambda_b^-1)^1/2
    iroot = 1.0 / root
    c = {
        "E": E, "D": D, "P": P, "ia": ia, "ib": ib, "pair": pair, "off_a": off_a, "off_b": off_b,
        "eye": torch.eye(D, dtype=beta.dtype, device=beta.device),
        "ZT": post.inputs.T.contiguous(),  # (D, M): support inputs, dim-major
        "iell": iell[:, None, :, None],  # (E, 1, D, 1): Lambda^-1/2 (dim-major broadcast)
        # (E + P, D, D): Lambda^-1/2 (x) Lambda^-1/2 for the mean's B, P (x) P for the pairs' Rt
        "outer": torch.cat((iell[:, :, None] * iell[:, None, :],
                            root[:, :, None] * root[:, None, :]))[:, None],
        "iroot_outer": (iroot[:, :, None] * iroot[:, None, :])[:, None],  # (P, 1, D, D)
        "log_sf2": post.signal_var.log(),
        "dense": beta[:, :, None] * beta[:, None, :] - W,  # (E, M, M): beta beta^T - W
        "wl": beta[off_a], "wr": beta[off_b],  # (P - E, M)
        "diag_add": torch.diag_embed(post.signal_var)[..., None],  # (E, E, 1)
        "diag_noise": torch.diag_embed(post.signal_var + post.noise_var)[..., None],
    }
    post.cache["moment_match"] = c
    return c


def _forward(c: dict[str, Any], beta: Tensor, m: Tensor, S: Tensor, mode: str) -> dict[str, Any]:
    """The moments without the constant diagonal (``s^2 [+ sn^2]``) of ``cov``, and what the
    reverse pass of :class:`_MomentMatch` needs.

    The ``(..., M, D)`` per-point quantities are held dim-major, ``(..., D, M)``: every
    elementwise op and reduction then runs along ``M`` (along ``D = 5`` they take several times
    longer: short, unvectorised inner loops).

    Args:
        c: :func:`_constants`.
        beta: ``(E, M)``.
        m: ``(Bt, D)`` input means.
        S: ``(Bt, D, D)`` input covariances.
        mode: ``"plain"`` (no grad), ``"jacobians"`` (no grad, keep the pair Jacobians) or
            ``"autograd"`` (differentiable by autograd, also w.r.t. the hyper-parameters).

    Returns:
        A dict with ``mean (E, Bt)``, ``cov (E, E, Bt)``, ``io (Bt, D, E)`` and intermediates.
    """
    E, eye, iell = c["E"], c["eye"], c["iell"]  # iell (E, 1, D, 1)
    S4 = S[None]  # (1, Bt, D, D), broadcast over outputs / pairs
    nu = c["ZT"] - m[:, :, None]  # (Bt, D, M): z_i - mu
    inn = nu * iell  # (E, Bt, D, M): Lambda^-1/2 nu

    # One batched Cholesky of the E + P small SPD matrices (eigenvalues >= 1 for PSD Sigma):
    # B_a = Lambda_a^-1/2 Sigma Lambda_a^-1/2 + I (mean), Rt_ab = P Sigma P + I with
    # P = (Lambda_a^-1 + Lambda_b^-1)^1/2 (pairs; det Rt = det R, R^-1 Sigma = P^-1 (I - Rt^-1) P^-1)
    A = torch.addcmul(eye, S4, c["outer"])  # (E + P, Bt, D, D)
    inv, half_logdet = _SPDInverse.apply(A) if mode == "autograd" else _spd_inverse(A)

    # ---- mean and input-output covariance
    t = inv[:E] @ inn  # (E, Bt, D, M): B^-1 Lambda^-1/2 nu
    lb = torch.exp((c["log_sf2"][:, None] - half_logdet[:E])[..., None] - 0.5 * (inn * t).sum(-2))
    lb = lb * beta[:, None, :]  # (E, Bt, M): beta_ai q_ai
    mean = lb.sum(-1)  # (E, Bt)
    w = (t @ lb[..., None])[..., 0]  # (E, Bt, D)
    V = w * iell[..., 0]  # (E, Bt, D): (Sigma + Lambda)^-1 sum_i lb_i nu_i
    io = S @ V.permute(1, 2, 0)  # (Bt, D, E)

    # ---- covariance over the pairs a <= b
    ia, ib = c["ia"], c["ib"]
    zeta = inn * iell  # (E, Bt, D, M): Lambda^-1 nu
    log_k = c["log_sf2"][:, None, None] - 0.5 * (inn * inn).sum(-2)  # (E, Bt, M): log k(z_i, mu)
    T = (eye - inv[E:]) * c["iroot_outer"]  # (P, Bt, D, D): R^-1 Sigma (symmetric)
    za, zb = zeta.index_select(0, ia), zeta.index_select(0, ib)  # (P, Bt, D, M)
    zaT, zbT = T @ za, T @ zb
    u = log_k.index_select(0, ia) + 0.5 * (zaT * za).sum(-2) - half_logdet[E:, :, None]  # (P, Bt, M)
    v = log_k.index_select(0, ib) + 0.5 * (zbT * zb).sum(-2)
    ones = torch.ones_like(u)[..., None, :]
    # log Q_ij = u_i + v_j + zaT_i . zb_j: a product of augmented (P, Bt, D + 2, M) factors
    left = torch.cat((zaT, u[..., None, :], ones), dim=-2)
    right = torch.cat((zb, ones, v[..., None, :]), dim=-2)
    args = (left, right, c["dense"], c["wl"], c["wr"])
    jac = None
    if mode == "autograd":
        s = _PairSums.apply(*args)
    else:
        s, jac = _pair_sums(*args, jacobians=mode == "jacobians")  # (P, Bt)
    cov = s[c["pair"]] - mean[:, None] * mean[None, :]  # (E, E, Bt)
    return {"mean": mean, "cov": cov, "io": io, "S": S, "inn": inn, "inv": inv, "t": t, "lb": lb,
            "V": V, "T": T, "za": za, "zb": zb, "zaT": zaT, "zbT": zbT, "jac": jac}


class _MomentMatch(torch.autograd.Function):
    """:func:`_forward` w.r.t. ``m (Bt, D)`` and ``S (Bt, D, D)`` with a hand-written reverse pass
    (the GP's posterior held constant). Notation as in :func:`_forward` (dim-major); ``g_x`` is the
    gradient w.r.t. ``x``. The pair sums give ``g_zaT, g_u, g_zb, g_v`` (:func:`_pair_vjp`); then
    ``u, v`` (``g_za += g_u zaT / 2``, ``g_zaT += g_u za / 2``, ``g_hld -= sum g_u``), ``zaT = T za``
    (``g_za += T^T g_zaT``, ``g_T = g_zaT za^T + g_zbT zb^T``), the gathers (index_add back to
    ``zeta`` and ``log k``), the mean's chain ``lb -> t = B^-1 inn``, and :func:`_spd_inverse_vjp`
    for all ``E + P`` small inverses at once, to ``g_S`` and ``g_nu``.
    """

    @staticmethod
    def forward(ctx: Any, m: Tensor, S: Tensor, c: dict[str, Any],
                beta: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """``mean (E, Bt)``, ``cov (E, E, Bt)`` (without the constant diagonal), ``io (Bt, D, E)``
        and ``V (E, Bt, D)`` (``Sigma^-1 io``, transposed)."""
        f = _forward(c, beta, m, S, "jacobians")
        # outputs go through save_for_backward: kept on ctx as attributes they would form a
        # reference cycle (output -> grad_fn -> ctx -> output) that leaks every graph
        ctx.c = c
        ctx.f = {k: v for k, v in f.items() if k not in ("mean", "cov", "io", "V")}
        ctx.save_for_backward(f["mean"], f["V"])
        return f["mean"], f["cov"], f["io"], f["V"]

    @staticmethod
    @once_differentiable
    def backward(ctx: Any, g_mean: Tensor, g_cov: Tensor, g_io: Tensor,
                 g_V: Tensor) -> tuple[Tensor | None, ...]:
        c, f = ctx.c, ctx.f
        mean, V = ctx.saved_tensors
        E, iell = c["E"], c["iell"]  # iell (E, 1, D, 1)
        S, inn, inv, t = f["S"], f["inn"], f["inv"], f["t"]
        lb, T = f["lb"], f["T"]
        za, zb, zaT, zbT = f["za"], f["zb"], f["zaT"], f["zbT"]

        # cov = s[pair] - mean mean^T
        g_sym = g_cov + g_cov.transpose(0, 1)  # (E, E, Bt)
        g_mean = g_mean - (g_sym * mean[None]).sum(1)
        g_s = torch.cat((torch.diagonal(g_cov, dim1=0, dim2=1).T, g_sym[c["off_a"], c["off_b"]]))  # (P, Bt)
        g_zaT, g_u, g_zb, g_v = _pair_vjp(g_s, c["wl"], c["wr"], f["jac"])  # (P, Bt, [D,] M)
        g_u4, g_v4 = g_u[..., None, :], g_v[..., None, :]
        g_zaT = g_zaT + 0.5 * g_u4 * za
        g_zbT = 0.5 * g_v4 * zb
        Tt = T.transpose(-1, -2)
        g_za = 0.5 * g_u4 * zaT + Tt @ g_zaT
        g_zb = g_zb + 0.5 * g_v4 * zbT + Tt @ g_zbT
        g_T = g_zaT @ za.transpose(-1, -2) + g_zbT @ zb.transpose(-1, -2)  # (P, Bt, D, D)
        ia, ib = c["ia"], c["ib"]
        g_zeta = torch.zeros_like(inn).index_add_(0, ia, g_za).index_add_(0, ib, g_zb)  # (E, Bt, D, M)
        g_logk = torch.zeros_like(lb).index_add_(0, ia, g_u).index_add_(0, ib, g_v)  # (E, Bt, M)

        # mean and io: io = S V^T, V = w o iell, w = t lb, lb = exp(e) beta, mean = sum lb
        g_Vt = S.transpose(-1, -2) @ g_io + g_V.permute(1, 2, 0)  # (Bt, D, E)
        g_S = g_io @ V.permute(1, 0, 2)  # (Bt, D, D)
        g_w = g_Vt.permute(2, 0, 1) * iell[..., 0]  # (E, Bt, D)
        g_lb = g_mean[..., None] + (g_w[..., None, :] @ t)[..., 0, :]  # (E, Bt, M)
        g_e = (g_lb * lb)[..., None, :]  # (E, Bt, 1, M)
        g_t = g_w[..., None] * lb[..., None, :] - 0.5 * g_e * inn  # (E, Bt, D, M)
        g_inn = (g_zeta * iell - g_logk[..., None, :] * inn - 0.5 * g_e * t
                 + inv[:E].transpose(-1, -2) @ g_t)
        g_inv = torch.cat((g_t @ inn.transpose(-1, -2), -g_T * c["iroot_outer"]))  # (E + P, Bt, D, D)
        g_hld = torch.cat((-g_e[..., 0, :].sum(-1), -g_u.sum(-1)))  # (E + P, Bt)
        g_A = _spd_inverse_vjp(inv, g_inv, g_hld)
        g_S = g_S + (g_A * c["outer"]).sum(0)
        g_m = -(g_inn * iell).sum((0, 3))  # (Bt, D)
        return g_m, g_S, None, None


def moment_match(
    gp: GaussianProcess | HasPosterior, mu: Tensor, Sigma: Tensor, include_noise: bool = True,
    io: Literal["cov", "scaled"] = "cov", mean_function: bool = False,
) -> tuple[Tensor, Tensor, Tensor]:
    """Exact predictive moments of the GP for a Gaussian input ``x~ ~ N(mu, Sigma)``.

    Args:
        gp: a fitted GP (exact or sparse), or anything with its ``posterior()`` (e.g. an RBF
            network policy in GP form).
        mu: ``(..., D)`` input mean.
        Sigma: ``(..., D, D)`` input covariance (positive semi-definite).
        include_noise: add the noise variances ``sn_a^2`` to the diagonal of ``cov``.
        io: ``"cov"`` returns ``Cov[x~, y]``; ``"scaled"`` returns ``Sigma^-1 Cov[x~, y] =
            (Sigma + Lambda)^-1 sum_i beta_i q_i nu_i`` (PILCO's ``V``: well defined for a singular
            ``Sigma``, and what chains a covariance through a feature map, ``Cov[x, y] ~= Cov[x,
            x~] V``).
        mean_function: the moments of the posterior *mean function* ``m(x~)`` only (PILCO's
            ``gp2``, its RBF policy): ``cov = beta^T Q beta - m m^T`` without the diagonal
            ``s^2 - tr(W Q) [+ sn^2]``; ``include_noise`` is then ignored.

    Returns:
        ``mean (..., E)``, ``cov (..., E, E)`` (symmetric, cross-covariances included) and
        ``io_cov (..., D, E)`` = Cov[x~, y] (or ``V``, see ``io``).

    Raises:
        ValueError: on mismatched shapes, or a ``Sigma`` that is not positive semi-definite.
    """
    post = gp.posterior().to(mu)
    c = _constants(post)
    beta = post.beta
    E, D = c["E"], c["D"]
    if mu.shape[-1] != D or Sigma.shape[-2:] != (D, D):
        raise ValueError(f"mu must be (..., {D}) and Sigma (..., {D}, {D}), got {tuple(mu.shape)} and "
                         f"{tuple(Sigma.shape)}")
    batch = torch.broadcast_shapes(mu.shape[:-1], Sigma.shape[:-2])
    Bt = math.prod(batch)
    if batch:
        m = mu.expand(*batch, D).reshape(Bt, D)
        S = Sigma.expand(*batch, D, D).reshape(Bt, D, D)
    else:  # one input: views only (fewer nodes in a long autograd graph, e.g. a propagated trajectory)
        m, S = mu[None], Sigma[None]
    grad = torch.is_grad_enabled()
    if grad and any(x.requires_grad for x in (post.inputs, beta, post.inv_kernel, post.lengthscales,
                                              post.signal_var, post.noise_var)):
        f = _forward(c, beta, m, S, "autograd")
        mean, cov, cross, V = f["mean"], f["cov"], f["io"], f["V"]
    elif grad and (m.requires_grad or S.requires_grad):
        mean, cov, cross, V = _MomentMatch.apply(m, S, c, beta)
    else:
        f = _forward(c, beta, m, S, "plain")
        mean, cov, cross, V = f["mean"], f["cov"], f["io"], f["V"]
    if io == "scaled":
        cross = V.permute(1, 2, 0)  # (Bt, D, E)
    elif io != "cov":
        raise ValueError(f"io must be 'cov' or 'scaled', got {io!r}")
    if not mean_function:
        cov = cov + (c["diag_noise"] if include_noise else c["diag_add"])
    if not batch:
        return mean[:, 0], cov[..., 0], cross[0]
    return (mean.T.reshape(*batch, E), cov.permute(2, 0, 1).reshape(*batch, E, E),
            cross.reshape(*batch, D, E))
