"""Hidden-scene recovery: TV-regularized least squares on differenced photos (eq. 11) and baselines.

Problem (per photo ``b`` and colour channel ``c``, all solved at once as one (B, C) stack)::

    f = argmin_{lower <= f <= upper}  1/2 ||W (D A f - D y)||^2 + lam_eff * TV(f)

with ``A`` the transport operator (scenes (B, C, h, w) -> photos (B, C, H, W)), ``D`` the wall
differencing (:class:`~torchperiscope.operators.Differencing`, cancels a slowly varying
background), ``W`` the weights of the differences (:func:`~torchperiscope.operators.edge_weights` of
the pixel weights; a difference counts iff both its pixels are valid). Without differencing the
data term is ``1/2 ||W (A f - y)||^2`` with the pixel weights.

**Background nuisance** (``background`` = a degree ``d``): eq. 7's ``b`` modelled as a smooth wall
polynomial ``B c`` (:func:`~torchperiscope.operators.polynomial_basis`, degree <= ``d``) with free
coefficients, minimized out in closed form: the data term becomes ``1/2 ||P W D (A f - y)||^2``
with ``P`` the projector orthogonal to ``W D B`` (:class:`~torchperiscope.operators.Complement`).
Differencing alone cancels a constant; ambient light from lamps and walls varies smoothly but not
constantly across the wall, and its differences are then fitted by the scene. Measured
(``experiments/fig5_fig7_reconstruction.py``, 50^2 from the 126^2 photo, lamp-shaped ambient
light, noise 45 dB of the signal, lam 5.6e-4): at SBR 1 / 0.5 degree 2 gives 20.15 / 19.33 dB
against 17.37 / 15.64 dB with differencing alone; without ambient light it costs 0.13 dB
(20.45 -> 20.31 dB), so use it when the room is lit.

**TV.** Isotropic, forward differences, Neumann boundary: ``TV(f) = sum_{r,c} sqrt(dx^2 + dz^2)``
with ``dx = f[r, c+1] - f[r, c]``, ``dz = f[r+1, c] - f[r, c]`` (zero past the last column/row), in
scene units per pixel, unnormalized (:func:`tv_norm`).

**Lambda normalization.** With ``z = W D y`` the differenced data and ``1`` the uniform unit scene,

    f_scale = ||z|| / ||W D A 1||            (level of a uniform scene explaining the data)
    lam_eff = lam * ||z||^2 / (f_scale * sqrt(h * w)) = lam * ||z|| * ||W D A 1|| / sqrt(h * w)

(with a background nuisance ``z = P W D y`` and ``||W D A 1||`` is taken before ``P``: it measures
the scene, while ``P`` shrinks a uniform scene's smooth image, 2.4x in norm for the D11 card at
degree 2, which would otherwise move the best ``lam`` by that factor), so the objective
divided by ``||z||^2`` reads ``1/2 ||W D (A f - y)||^2 / ||z||^2 + lam * R(f)``
with ``R(f) = TV(f) / (f_scale * sqrt(h * w))``. **Meaning of lam:** the weight, relative to the
misfit of the empty scene (1/2 at ``f = 0``), of a normalized TV in which one straight edge across
a square scene with a jump of ``f_scale`` counts 1. Consequences, all exact: ``y -> alpha * y``
gives ``f -> alpha * f`` (exposure), ``A -> c * A`` gives ``f -> f / c``, ``W -> beta * W`` leaves
``f`` unchanged, and since the discrete TV of a given physical scene grows like ``sqrt(h * w)``
the same ``lam`` means the same regularization at any scene resolution (measured on one simulated
card-occluder photo of a 100 x 100 scene, reconstructed at 20 x 20, 25 x 25 and 50 x 50: the
PSNR-best ``lam`` on a quarter-decade grid was 10^-2.5, 10^-2.75, 10^-2.75). ``lam_eff`` does not
depend on the step size or on an estimate of ``||A||``, so fixed steps, backtracking, the Gram path
and learned steps all solve the same problem; each (photo, channel) gets its own ``lam_eff``.
(The alternative of a fixed per-step prox threshold ``lam * f_scale``, i.e. ``lam_eff = lam * L *
f_scale``, ties the problem to the estimate of ``L = ||W D A||^2``, which falls faster than
``1 / sqrt(h w)``; on the same photo its best ``lam`` drifted by 2x over those resolutions.)
Typical values: 1e-3 to 1e-2.
"""

from __future__ import annotations

import math
import time
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from functools import partial

import torch
from torch import nn

from torchperiscope._checks import (
    PeriscopeError,
    check_batch,
    check_finite,
    check_int,
    check_positive,
    check_shape,
)
from torchperiscope.operators import (
    Complement,
    Composition,
    Dense,
    Differencing,
    LinearOperator,
    Weighted,
    div2d,
    edge_weights,
    grad2d,
    polynomial_basis,
)

__all__ = [
    "tv_norm",
    "prox_tv",
    "History",
    "tv_fista",
    "least_squares",
    "tikhonov",
    "NormalEquations",
    "fit_scale",
    "select_lambda",
    "UnrolledTVFISTA",
]

_MARGIN = 1.05  # safe step 1 / (margin * L): power iteration underestimates L
# A product with an explicit matrix and a few right-hand sides streams the matrix from memory: about
# 4x the time per multiply-add of a matrix-matrix product (measured, 126^2 x 50^2 float32 transport,
# 3 channels, CPU: 5.7 vs 22-26 GMAC/s). See _use_gram for the cost model.
_STREAM = 4


def tv_norm(f: torch.Tensor, dtype: torch.dtype | None = None) -> torch.Tensor:
    """Isotropic TV of ``f`` (..., h, w) -> (...): ``sum sqrt(dx^2 + dz^2)`` (see module docs).

    ``dtype``: accumulate the sum in this dtype (e.g. float64 for objective values). Its gradient
    is 0 (a subgradient) where ``f`` is locally flat, not NaN.
    """
    if not isinstance(f, torch.Tensor) or f.ndim < 2 or not f.is_floating_point():
        got = f"{tuple(f.shape)} {f.dtype}" if isinstance(f, torch.Tensor) else type(f).__name__
        raise PeriscopeError(f"f: expected a floating tensor of shape (..., h, w), got {got}")
    sq = grad2d(f).square().sum(-3)  # (vector_norm over dim -3 is ~100x slower on CPU)
    mag = torch.where(sq > 0, sq.clamp_min(torch.finfo(sq.dtype).tiny).sqrt(), 0.0)
    return mag.sum((-2, -1), dtype=dtype)


def _box(x: torch.Tensor, lower: float | None, upper: float | None) -> torch.Tensor:
    return x if lower is None and upper is None else x.clamp(lower, upper)


def _check_box(lower: float | None, upper: float | None) -> None:
    for name, v in (("lower", lower), ("upper", upper)):
        if v is not None and not math.isfinite(float(v)):
            raise PeriscopeError(f"{name}: expected a finite number or None, got {v!r}")
    if lower is not None and upper is not None and not float(lower) < float(upper):
        raise PeriscopeError(f"upper: expected upper > lower = {lower}, got {upper}")


def prox_tv(
    v: torch.Tensor,
    t: float | torch.Tensor,
    lower: float | None = 0.0,
    upper: float | None = None,
    n_iter: int = 50,
    dual: torch.Tensor | None = None,
    tol: float | torch.Tensor = 0.0,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Box-constrained TV prox: ``argmin_{lower <= u <= upper} 1/2 ||u - v||^2 + t TV(u)``.

    Beck–Teboulle fast gradient projection (FGP) on the dual ``p`` (``|p_rc| <= 1``) with step
    ``1 / (8 t)`` (``||grad2d||^2 < 8``) and the box folded into the primal map
    ``u(p) = clip(v + t div p)``. Differentiable (unrolled; safe at ``p = 0``) when ``tol = 0``.

    Args:
        v: (..., h, w), e.g. (B, C, h, w).
        t: threshold >= 0, a float or a tensor broadcastable to ``v.shape[:-2]`` (one per image).
        lower, upper: box bounds (``None``: unbounded).
        n_iter: FGP iterations.
        dual: (..., 2, h, w) warm start (the returned dual of a previous call), default zeros.
        tol: per-image early stop (a float or a tensor broadcastable to ``v.shape[:-2]``): an image
            stops once its primal iterate changes by at most ``tol`` relative in one iteration; the
            others go on (so an image's result does not depend on the rest of the batch). ``0``:
            run ``n_iter`` iterations.

    Returns:
        ``(u, dual)``, shapes of ``v`` and (..., 2, h, w).
    """
    if not isinstance(v, torch.Tensor) or v.ndim < 2 or not v.is_floating_point():
        got = f"{tuple(v.shape)} {v.dtype}" if isinstance(v, torch.Tensor) else type(v).__name__
        raise PeriscopeError(f"v: expected a floating tensor of shape (..., h, w), got {got}")
    check_finite(v, "v")
    _check_box(lower, upper)
    check_int(n_iter, "n_iter")
    t = torch.as_tensor(t, dtype=v.dtype, device=v.device)
    if not bool(torch.isfinite(t).all()) or bool((t < 0).any()):
        raise PeriscopeError(f"t: expected finite thresholds >= 0, got {t.detach().flatten()[:4].tolist()}")
    lead = tuple(v.shape[:-2])
    pairs = zip(t.shape[::-1], lead[::-1], strict=False)
    if t.ndim > len(lead) or any(a not in (1, b) for a, b in pairs):
        raise PeriscopeError(
            f"t: expected a shape broadcastable to v's leading dims {lead}, got {tuple(t.shape)}"
        )
    p = torch.zeros(*v.shape[:-2], 2, *v.shape[-2:], dtype=v.dtype, device=v.device) if dual is None else dual
    if p.shape[-3:] != (2, *v.shape[-2:]):
        raise PeriscopeError(
            f"dual: expected shape (..., 2, {v.shape[-2]}, {v.shape[-1]}), got {tuple(p.shape)}"
        )
    t_u = t[..., None, None].expand(v.shape[:-2] + (1, 1))
    inv = (t_u > 0) / (8 * t_u + (t_u == 0))  # 1 / (8 t), 0 where t == 0 (gradient-safe)
    inv = inv[..., None, :, :]
    tol = torch.as_tensor(tol, dtype=v.dtype, device=v.device)
    if not bool(torch.isfinite(tol).all()) or bool((tol < 0).any()):
        raise PeriscopeError(
            f"tol: expected finite tolerances >= 0, got {tol.detach().flatten()[:4].tolist()}"
        )
    if bool((tol > 0).any()):
        lead, (h, w) = v.shape[:-2], v.shape[-2:]
        n = math.prod(lead)
        p = _fgp_compact(
            v.reshape(n, h, w), t_u.reshape(n, 1, 1), inv.reshape(n, 1, 1, 1),
            p.expand(*lead, 2, h, w).reshape(n, 2, h, w), lower, upper, n_iter, tol.expand(lead).reshape(n),
        ).reshape(*lead, 2, h, w)
    else:
        r, tk = p, 1.0
        for _ in range(n_iter):
            p, r, tk = _fgp_step(v, t_u, inv, p, r, tk, lower, upper)
    return _box(torch.addcmul(v, t_u, div2d(p)), lower, upper), p


def _fgp_step(v, t_u, inv, p, r, tk, lower, upper, u=None):
    """One FGP iteration from the extrapolated dual ``r`` (``u`` = its primal, if known)."""
    if u is None:
        u = _box(torch.addcmul(v, t_u, div2d(r)), lower, upper)
    q = torch.addcmul(r, inv, grad2d(u))
    p_new = q * torch.rsqrt((q * q).sum(-3, keepdim=True).clamp_min(1))  # onto |p| <= 1
    tk_new = (1 + math.sqrt(1 + 4 * tk * tk)) / 2
    return p_new, torch.add(p_new, p_new - p, alpha=(tk - 1) / tk_new), tk_new


def _fgp_compact(v, t_u, inv, p, lower, upper, n_iter, tol):
    """FGP on n images (n, h, w) with a per-image early stop: an image stops once its primal changes
    by at most ``tol`` (n,) relative and keeps its dual; the iterations go on over the images still
    active only (gathered, so a finished image costs nothing). Returns the duals (n, 2, h, w)."""
    out = p.clone()
    idx = torch.arange(v.shape[0], device=v.device)
    r, tk, u_prev = p, 1.0, None
    for _ in range(n_iter):
        u = _box(torch.addcmul(v, t_u, div2d(r)), lower, upper)
        if u_prev is not None:
            change = torch.linalg.vector_norm((u - u_prev).flatten(-2), dim=-1)
            act = change > tol * torch.linalg.vector_norm(u.flatten(-2), dim=-1)
            if not bool(act.all()):
                out[idx[~act]] = p[~act]
                if not bool(act.any()):
                    return out
                keep = act.nonzero().squeeze(1)
                idx, v, t_u, inv, tol, p, r, u = (x[keep] for x in (idx, v, t_u, inv, tol, p, r, u))
        u_prev = u
        p, r, tk = _fgp_step(v, t_u, inv, p, r, tk, lower, upper, u)
    out[idx] = p
    return out


@dataclass
class _Problem:
    """The assembled data term ``g(f) = 1/2 ||K f - z||^2`` of one (B, C) stack (internal).

    ``forward(f)`` returns ``u = K f`` (plain path) or ``u = K^T K f`` (Gram path); everything else
    is computed from ``u``, which is linear in ``f``, so extrapolated points need no extra product.
    """

    K: LinearOperator
    z: torch.Tensor  # (B, C, *K.out_shape)
    lam_eff: torch.Tensor  # (B, C), dtype of y
    k1sq: torch.Tensor  # (B, C) float64: ||K 1||^2 / N, Rayleigh quotient of the uniform scene
    Q: Dense | None = None  # K^T K (Gram path)
    b: torch.Tensor | None = None  # K^T z (Gram path)
    zz: torch.Tensor | None = None  # ||z||^2 per item, float64 (Gram path)

    def forward(self, f: torch.Tensor) -> torch.Tensor:
        return self.Q.apply(f) if self.Q is not None else self.K.apply(f)

    def grad(self, u: torch.Tensor) -> torch.Tensor:
        return u - self.b if self.Q is not None else self.K.adjoint(u - self.z)

    def data(self, f: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """``g(f)`` per item, accumulated in float64: (B, C)."""
        if self.Q is not None:
            return (f * (0.5 * u - self.b)).flatten(2).sum(-1, dtype=torch.float64) + 0.5 * self.zz
        return 0.5 * (u - self.z).square().flatten(2).sum(-1, dtype=torch.float64)

    def quad(
        self, d: torch.Tensor, du: torch.Tensor, u_ref: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``||K d||^2`` per item from ``du = forward(d)`` and a bound on its rounding error."""
        eps = 32 * torch.finfo(du.dtype).eps
        scale = torch.linalg.vector_norm(u_ref.double().flatten(2), dim=-1)
        if self.Q is not None:
            d64 = d.double().flatten(2)
            return (d64 * du.double().flatten(2)).sum(-1), eps * scale * torch.linalg.vector_norm(d64, dim=-1)
        du64 = du.double().flatten(2)
        return du64.square().sum(-1), eps * scale * torch.linalg.vector_norm(du64, dim=-1)

    def lipschitz(self, rtol: float = 1e-4) -> torch.Tensor:
        """``L = ||K||^2`` per item (power iteration, float64), (B, C).

        Block power iteration (:meth:`~torchperiscope.operators.LinearOperator.sqnorm`) stopped at a
        relative change <= ``rtol`` underestimates by about ``rtol / (1 - r^2)``, ``r`` the ratio of
        the 5th to the 1st eigenvalue: 1e-4 stays far inside the 1.05 margin of the step. Measured
        on ``D A`` of the D11 card at 25^2, 40^2 and 50^2 (126^2 wall): 16-21 iterations (50-70 ms,
        a fifth of a 50^2 3-channel solve), underestimates <= 2.5e-4; 1e-3 would save 5 iterations
        but left a 2.8 % underestimate on a small random problem with a small eigengap.
        """
        # Q = K^T K is symmetric PSD: lambda_max(Q) = sqrt(lambda_max(Q^T Q))
        L = self.Q.sqnorm(rtol=rtol).sqrt() if self.Q is not None else self.K.sqnorm(rtol=rtol)
        return L.expand(self.lam_eff.shape)


def _time(op: LinearOperator) -> float:
    """Estimated time of one application to one image, in matrix-matrix multiply-adds."""
    if isinstance(op, Composition):
        return _time(op.outer) + _time(op.inner)
    return op.cost() * (_STREAM if isinstance(op, Dense) else 1)


def _use_gram(K: LinearOperator, n_images: int, n_iter: int) -> bool:
    """The cost model of ``gram="auto"``: is the explicit ``N x N`` Gram cheaper over ``n_iter``?

    In multiply-adds at matrix-matrix speed (:meth:`~torchperiscope.operators.LinearOperator.cost`,
    explicit matrices streamed at ``_STREAM`` times that): a plain iteration applies ``K`` and
    ``K^T`` to every image, ``2 n_images time(K)``; a Gram iteration applies the explicit Gram,
    ``n_images _STREAM N^2``; building each distinct Gram costs ``N cost(K)`` (one product with
    ``K^T`` per unit vector, matrix-matrix). The Gram is used when ``N <= M / 2`` and
    ``build + n_iter gram_iteration < n_iter plain_iteration``. Examples: a dense 126^2 x 50^2
    ``A`` with 3 channels breaks even after ~110 iterations; the compressed
    :class:`~torchperiscope.operators.KroneckerSum` of a card's transport never does (its
    iteration is cheaper than the Gram's).
    """
    N, M = K.in_size, K.out_size
    if 2 * N > M:
        return False
    build = math.prod(K.batch_shape) * N * K.cost()
    return build + n_iter * n_images * _STREAM * N * N < n_iter * 2 * n_images * _time(K)


def _squeeze_gram(G: torch.Tensor) -> torch.Tensor:
    """(*batch, N, N) from ``gram_matrix`` -> the Dense layout (N, N), (B, N, N) or (B, C, N, N)."""
    if G.ndim == 4 and G.shape[1] == 1:
        G = G[:, 0]
    return G[0] if G.ndim == 3 and G.shape[0] == 1 else G


def _real_data(A_op: LinearOperator, y: torch.Tensor, *, match: bool = True) -> torch.Tensor:
    """``y`` as real floating photos: integer and bool data are cast to the operator's dtype (the
    default dtype for one that follows its input); with ``match`` a floating ``y`` must have the
    operator's dtype. Shapes and values are :func:`_build`'s to check."""
    if not isinstance(y, torch.Tensor) or not isinstance(A_op, LinearOperator):
        return y
    if y.is_complex():
        raise PeriscopeError(f"y: expected real photos, got dtype {y.dtype}")
    if not y.is_floating_point():
        return y.to(A_op.dtype if A_op.dtype is not None else torch.get_default_dtype())
    if match and A_op.dtype not in (None, y.dtype):
        raise PeriscopeError(
            f"y: dtype {y.dtype} differs from the operator's {A_op.dtype}; convert one of them"
        )
    return y


def _build(
    A_op: LinearOperator,
    y: torch.Tensor,
    lam: float | torch.Tensor,
    weights: torch.Tensor | None,
    differencing: bool,
    gram: bool | str,
    n_iter: int,
    background: int | None = None,
    nuisance: torch.Tensor | None = None,
) -> _Problem:
    """Validate inputs and assemble ``K = W D A``, its data ``z`` and ``lam_eff`` (see module docs)."""
    if not isinstance(A_op, LinearOperator) or len(A_op.in_shape) != 2 or len(A_op.out_shape) != 2:
        raise PeriscopeError(
            f"A_op: expected a LinearOperator from scenes (h, w) to photos (H, W), got {A_op!r}"
        )
    H, W = A_op.out_shape
    h, w = A_op.in_shape
    check_shape(y, ["B", "C", H, W], "y")
    check_finite(y, "y")
    B, C = y.shape[:2]
    if A_op.batch_shape and any(a not in (1, n) for a, n in zip(A_op.batch_shape, (B, C), strict=True)):
        raise PeriscopeError(
            f"A_op: expected a batch shape compatible with (B, C) = ({B}, {C}) of y, got {A_op.batch_shape}"
        )
    if gram not in (True, False, "auto"):
        raise PeriscopeError(f"gram: expected True, False or 'auto', got {gram!r}")
    if isinstance(lam, torch.Tensor):
        if lam.numel() != 1 or not bool(torch.isfinite(lam)) or bool(lam < 0):
            raise PeriscopeError(f"lam: expected a finite number >= 0, got {lam}")
    else:
        check_positive(lam, "lam", strict=False)
    T = [Differencing(H, W)] if differencing else []  # the data transform, innermost first
    if weights is not None:
        check_shape(weights, ["*", "*", H, W], "weights")
        if weights.shape[0] not in (1, B) or weights.shape[1] not in (1, C):
            raise PeriscopeError(
                f"weights: expected shape (1 | {B}, 1 | {C}, {H}, {W}), got {tuple(weights.shape)}"
            )
        check_finite(weights, "weights")
        if bool((weights < 0).any()):
            raise PeriscopeError(
                f"weights: expected non-negative weights, found {int((weights < 0).sum())} negative"
            )
        wk = (edge_weights(weights) if differencing else weights).to(y.dtype)
        empty = (wk.flatten(2) == 0).all(-1)
        if bool(empty.any()):
            b, c = (int(i) for i in empty.nonzero()[0])
            what = "every pair of neighbouring pixels" if differencing else "every pixel"
            raise PeriscopeError(f"weights: exclude {what} (all weights zero) for photo {b}, channel {c}")
        T.append(Weighted(wk))
    basis = torch.zeros(0, 1, 1, H, W, dtype=y.dtype, device=y.device)  # (k, b, c, H, W)
    if check_int(background, "background", 0, optional=True, what="a polynomial degree") is not None:
        basis = polynomial_basis(H, W, background, not differencing, y.dtype, y.device)[:, None, None]
    if nuisance is not None:
        check_shape(nuisance, ["*", "K", H, W], "nuisance")
        check_finite(nuisance, "nuisance")
        check_batch(nuisance, B, "nuisance")
        extra = nuisance.to(device=y.device, dtype=y.dtype).movedim(1, 0)[:, :, None]  # (K, b, 1, H, W)
        basis = torch.cat([basis.expand(-1, extra.shape[1], -1, -1, -1), extra])
    if basis.shape[0]:  # the nuisance through the same transform as the data: (b, c, k, *out)
        for op in T:
            basis = op.apply(basis)
        T.append(Complement(basis.movedim(0, 2), basis.shape[3:]))
    K, z = A_op, y
    ones = torch.ones(1, 1, h, w, dtype=y.dtype, device=y.device)
    u1, k1 = A_op.apply(ones), None
    for op in T:
        if isinstance(op, Complement):  # lam's scene scale: the uniform scene before the nuisance
            k1 = torch.linalg.vector_norm(u1.double().flatten(-len(op.in_shape)), dim=-1).expand(B, C)
        K, z, u1 = op @ K, op.apply(z), op.apply(u1)
    z = z.expand(B, C, *K.out_shape)
    k1sq = torch.linalg.vector_norm(u1.double().flatten(-len(K.out_shape)), dim=-1).square().expand(B, C)
    if not bool(torch.isfinite(k1sq).all()):
        raise PeriscopeError("A_op: the operator returned non-finite values (for a uniform scene)")
    if bool((k1sq == 0).any()):
        raise PeriscopeError(
            "A_op: a uniform scene gives zero (weighted, differenced) data, so lam cannot be normalized"
        )
    k1 = k1sq.sqrt() if k1 is None else k1
    zn = torch.linalg.vector_norm(z.double().flatten(2), dim=-1)
    lam_eff = (lam * zn * k1 / math.sqrt(h * w)).to(y.dtype)
    prob = _Problem(K, z, lam_eff, k1sq / (h * w))
    if gram == "auto":
        gram = _use_gram(K, B * C, n_iter)
    if gram:
        prob.Q = Dense(_squeeze_gram(K.gram_matrix()), (h, w), (h, w))
        prob.b = K.adjoint(z)
        prob.zz = zn.square()
    return prob


@dataclass
class History:
    """What :func:`tv_fista` did, one entry per iteration.

    Attributes:
        objective: full objective (data + ``lam_eff`` TV) after each iteration, (B, C) float64.
        step: step size used, (B, C) float64.
        rel_change: ``max ||T(y) - y|| / ||y||`` over the stack, ``T`` the forward-backward step
            at the extrapolated point ``y``; zero exactly at a minimizer.
        time: seconds per iteration (excluding the callback).
        lam_eff: the effective TV weight, (B, C).
        setup_time: seconds spent before the first iteration (validation, Gram, ``L``).
        gram: whether the Gram path was used.
        converged: stopped because ``rel_change <= tol``.
    """

    objective: list[torch.Tensor] = field(default_factory=list)
    step: list[torch.Tensor] = field(default_factory=list)
    rel_change: list[float] = field(default_factory=list)
    time: list[float] = field(default_factory=list)
    lam_eff: torch.Tensor | None = None
    setup_time: float = 0.0
    gram: bool = False
    converged: bool = False

    @property
    def n_iter(self) -> int:
        return len(self.time)


def tv_fista(
    A_op: LinearOperator,
    y: torch.Tensor,
    lam: float,
    *,
    weights: torch.Tensor | None = None,
    differencing: bool = True,
    lower: float | None = 0.0,
    upper: float | None = None,
    max_iter: int = 500,
    tol: float = 1e-5,
    monotone: bool = False,
    accelerate: bool = True,
    restart: bool = True,
    step: float | str | None = None,
    inner_iter: int = 100,
    inner_tol: float = 0.01,
    callback: Callable[[int, torch.Tensor, History], bool | None] | None = None,
    x0: torch.Tensor | None = None,
    gram: bool | str = "auto",
    background: int | None = None,
    nuisance: torch.Tensor | None = None,
) -> tuple[torch.Tensor, History]:
    """Solve eq. 11 (see the module docs for the objective and the meaning of ``lam``) by FISTA.

    All photos and colour channels are iterated together, each with its own step, momentum,
    stopping of the inner prox and stopping rule (an item that has converged is held while the
    others go on), so a photo's result does not depend on the rest of the batch. The
    TV prox is :func:`prox_tv`, its dual warm-started across outer iterations. Not differentiable
    (runs under ``torch.no_grad``); see :class:`UnrolledTVFISTA`.

    Args:
        A_op: transport operator, scenes (B, C, h, w) -> photos (B, C, H, W), batch shape ``()`` or
            compatible with (B, C).
        y: photos (B, C, H, W), linear RGB, finite, in ``A_op``'s dtype (integer data, e.g. raw
            counts, are converted to it).
        lam: normalized TV weight >= 0.
        weights: pixel weights (1 | B, 1 | C, H, W) >= 0; 0 excludes a pixel (with differencing,
            every difference it is part of).
        differencing: fit ``D A f`` to ``D y`` (eq. 11) rather than ``A f`` to ``y``.
        lower, upper: box on ``f`` (default non-negative).
        max_iter, tol: stop after ``max_iter`` iterations or when ``rel_change <= tol`` for every
            item (in float32 ``rel_change`` bottoms out near 1e-7 to 1e-6).
        monotone: MFISTA (Beck & Teboulle 2009): the objective never increases.
        accelerate: ``False`` gives plain ISTA (the baseline).
        restart: adaptive restart (O'Donoghue & Candès 2015, function scheme): an item's momentum
            is reset when its objective goes up. Without it FISTA with an inexact prox can stall
            (measured: ``rel_change`` stuck near 1e-3 on one of eight 50 x 50 photos).
        step: ``None``: ``1 / (1.05 L)`` with ``L = ||W D A||^2`` by power iteration; a float: that
            fixed step; ``"backtracking"``: Beck–Teboulle backtracking (``L`` doubled until the
            quadratic upper bound holds, per photo and channel, from the uniform scene's Rayleigh
            quotient).
        inner_iter, inner_tol: the TV prox of each photo and channel stops after ``inner_iter`` FGP
            iterations, or earlier once its iterate changes by at most ``inner_tol`` times that
            item's previous ``rel_change`` (relative): the prox gets more accurate as FISTA
            converges, which FISTA with an inexact prox needs (a fixed 10 or 30 FGP iterations
            left relative objective gaps of 1e-3 and 1e-5 on a 50 x 50 scene). ``inner_tol=0``
            runs ``inner_iter`` iterations every time.
        callback: ``callback(it, f, history)`` after each iteration; a truthy return stops.
        x0: starting scene (B, C, h, w); default zeros.
        gram: use the precomputed ``K^T K`` (N x N) and ``K^T z`` so an iteration costs O(N^2)
            instead of two products with ``K``. ``"auto"``: when ``N <= M / 2`` and building it
            plus ``max_iter`` Gram iterations is estimated cheaper than ``max_iter`` plain ones
            (the cost model of ``_use_gram``: operator costs from
            :meth:`~torchperiscope.operators.LinearOperator.cost`). For the transport of
            :func:`~torchperiscope.transport.transport_operator` on the separable path (a
            compressed Kronecker sum) the plain path wins; for a dense matrix, after ~100
            iterations.
        background: degree of a smooth wall polynomial that is a free nuisance (ambient light,
            light from outside the scene rectangle; see the module docs); ``None``: none beyond
            what differencing cancels (with differencing, 0 is the same).
        nuisance: optional wall images (B | 1, K, H, W) with free coefficients per photo and
            channel, minimized out with the polynomial (light of a known shape; a noisy image
            as regressor fits its own noise: see :mod:`torchperiscope.localization`'s drift).

    Returns:
        ``(f, history)``: the scene (B, C, h, w) in ``y``'s dtype and a :class:`History`.

    Raises:
        PeriscopeError: bad input (naming the argument), or a non-finite objective during the
        iterations (e.g. a fixed ``step`` that is too large).

    Example:
        >>> from torchperiscope.operators import Dense
        >>> gen = torch.Generator().manual_seed(0)
        >>> op = Dense(torch.rand(13 * 11, 7 * 5, generator=gen, dtype=torch.float64), (13, 11), (7, 5))
        >>> y = op.apply(torch.rand(2, 3, 7, 5, generator=gen, dtype=torch.float64)) + 0.5  # + background
        >>> f, hist = tv_fista(op, y, 1e-3)
        >>> f.shape, hist.gram, hist.converged
        (torch.Size([2, 3, 7, 5]), True, True)
    """
    check_int(max_iter, "max_iter")
    check_int(inner_iter, "inner_iter")
    check_positive(inner_tol, "inner_tol", strict=False)
    check_positive(tol, "tol", strict=False)
    _check_box(lower, upper)
    backtrack = step == "backtracking"
    if not (step is None or backtrack or isinstance(step, (int, float))):
        raise PeriscopeError(f"step: expected None, a positive number or 'backtracking', got {step!r}")
    if isinstance(step, (int, float)):
        check_positive(step, "step")
    if callback is not None and not callable(callback):
        raise PeriscopeError(f"callback: expected a callable or None, got {type(callback).__name__}")
    y = _real_data(A_op, y)
    with torch.no_grad():
        t_setup = time.perf_counter()
        prob = _build(A_op, y, lam, weights, differencing, gram, max_iter, background, nuisance)
        B, C = y.shape[:2]
        if x0 is None:
            f = torch.zeros(B, C, *A_op.in_shape, dtype=y.dtype, device=y.device)
        else:
            check_shape(x0, [B, C, *A_op.in_shape], "x0")
            check_finite(x0, "x0")
            f = x0.to(y.dtype)
        if backtrack:
            Lk = prob.k1sq.clone()
        elif step is None:
            Lk = _MARGIN * prob.lipschitz()
        else:
            Lk = torch.full((B, C), 1 / float(step), dtype=torch.float64, device=y.device)
        lam_eff = prob.lam_eff
        lam64 = lam_eff.double()
        u_f = prob.forward(f)
        obj_f = prob.data(f, u_f) + lam64 * tv_norm(f, torch.float64)
        y_, u_y = f, u_f
        tk, dual = torch.ones(B, C, dtype=y.dtype, device=y.device), None  # momentum, per item
        rel_item = torch.ones(B, C, dtype=y.dtype, device=y.device)  # per-item rel_change of the last step
        done = torch.zeros(B, C, dtype=torch.bool, device=y.device)  # items held after converging
        hist = History(lam_eff=lam_eff, gram=prob.Q is not None)
        hist.setup_time = time.perf_counter() - t_setup
        for it in range(max_iter):
            t_iter = time.perf_counter()
            g = prob.grad(u_y)
            while True:
                s = (1 / Lk).to(y.dtype)
                v = y_ - s[..., None, None] * g
                z, dual_z = prox_tv(v, s * lam_eff, lower, upper, inner_iter, dual, inner_tol * rel_item)
                u_z = prob.forward(z)
                if not backtrack:
                    break
                d = z - y_
                q, err = prob.quad(d, u_z - u_y, u_z)
                ok = (q <= Lk * d.double().flatten(2).square().sum(-1) + err) | done
                if bool(ok.all()):
                    break
                Lk = torch.where(ok, Lk, 2 * Lk)
            dual = dual_z
            obj_z = prob.data(z, u_z) + lam64 * tv_norm(z, torch.float64)
            if not bool(torch.isfinite(obj_z).all()):
                raise PeriscopeError(
                    f"tv_fista: the objective became non-finite at iteration {it} (step too large, or "
                    "non-finite values from A_op)"
                )
            ny = torch.linalg.vector_norm(y_.flatten(2), dim=-1)
            nz = torch.linalg.vector_norm(z.flatten(2), dim=-1)
            dz = torch.linalg.vector_norm((z - y_).flatten(2), dim=-1)
            rel_item = dz / torch.maximum(ny, nz).clamp_min(torch.finfo(y.dtype).tiny)
            rel = float(rel_item[~done].max())
            went_up = obj_z > obj_f
            per_u = (B, C, *(1,) * (u_z.ndim - 2))  # broadcasts a (B, C) tensor over u
            if monotone:
                f_new = torch.where(went_up[..., None, None], f, z)
                u_new, obj_new = (
                    torch.where(went_up.reshape(per_u), u_f, u_z),
                    torch.where(went_up, obj_f, obj_z),
                )
            else:
                f_new, u_new, obj_new = z, u_z, obj_z
            if accelerate:
                if restart:
                    tk = torch.where(went_up, 1.0, tk)
                tk_new = (1 + torch.sqrt(1 + 4 * tk * tk)) / 2
                a, c = tk / tk_new, (tk - 1) / tk_new
                y_ = f_new + a[..., None, None] * (z - f_new) + c[..., None, None] * (f_new - f)
                u_y = u_new + a.reshape(per_u) * (u_z - u_new) + c.reshape(per_u) * (u_new - u_f)
                tk = tk_new
            else:
                y_, u_y = f_new, u_new
            if bool(done.any()):  # converged items keep their state
                hold, hold_u = done[..., None, None], done.reshape(per_u)
                f_new, y_ = torch.where(hold, f, f_new), torch.where(hold, f, y_)
                u_new, u_y = torch.where(hold_u, u_f, u_new), torch.where(hold_u, u_f, u_y)
                obj_new = torch.where(done, obj_f, obj_new)
            f, u_f, obj_f = f_new, u_new, obj_new
            done = done | (rel_item <= tol)
            hist.time.append(time.perf_counter() - t_iter)
            hist.objective.append(obj_f)
            hist.step.append(1 / Lk)
            hist.rel_change.append(rel)
            if callback is not None and callback(it, f, hist):
                break
            if bool(done.all()):
                hist.converged = True
                break
    return f, hist


class NormalEquations:
    """Closed-form least squares and Tikhonov solutions of one problem, for any number of ``lam``.

    ``f(lam) = argmin 1/2 ||W D (A f - y)||^2 + mu/2 ||f||^2`` with ``mu = lam * trace(K^T K) / N``
    (``K = W D A``; ``lam`` relative to the mean eigenvalue of ``K^T K``: exposure- and
    scale-invariant). The Gram ``K^T K`` (``N x N``, float64; by the Kronecker formula for a
    differenced :class:`~torchperiscope.operators.KroneckerSum`) is built and eigendecomposed
    once, ``K^T K = V diag(e) V^T``; each call is then two ``N x N`` products,
    ``f = V diag(1 / (e + mu)) V^T K^T z``. Eigenvalues ``e + mu`` below ``N eps max(e)`` count as
    zero, so a singular system (``lam = 0`` with a rank-deficient ``K``) gets the minimum-norm
    solution. No box.

    Args:
        A_op, y, weights, differencing, background, nuisance: as in :func:`tv_fista`.

    Example:
        >>> from torchperiscope.operators import Dense
        >>> gen = torch.Generator().manual_seed(0)
        >>> op = Dense(torch.rand(13 * 11, 7 * 5, generator=gen, dtype=torch.float64), (13, 11), (7, 5))
        >>> y = op.apply(torch.rand(1, 3, 7, 5, generator=gen, dtype=torch.float64))
        >>> ne = NormalEquations(op, y)
        >>> [tuple(ne(lam).shape) for lam in (0.0, 1e-3)]
        [(1, 3, 7, 5), (1, 3, 7, 5)]
    """

    def __init__(
        self,
        A_op: LinearOperator,
        y: torch.Tensor,
        weights: torch.Tensor | None = None,
        differencing: bool = True,
        background: int | None = None,
        nuisance: torch.Tensor | None = None,
    ):
        if not isinstance(A_op, LinearOperator):
            raise PeriscopeError(f"A_op: expected a LinearOperator, got {type(A_op).__name__}")
        y = _real_data(A_op, y, match=False)  # solved in float64 whatever the dtypes
        A64 = A_op.to(torch.float64)
        prob = _build(A64, y.double(), 0.0, weights, differencing, False, 1, background, nuisance)
        G = prob.K.gram_matrix()  # (*batch, N, N), batch () or (B | 1, C | 1): broadcasts over (B, C)
        N = G.shape[-1]
        self.mean_eig = G.diagonal(dim1=-2, dim2=-1).sum(-1) / N  # (*batch)
        self.eig, self.V = torch.linalg.eigh(G)  # G = V diag(eig) V^T, once for every lam
        self.Vtb = self.V.mT @ prob.K.adjoint(prob.z).flatten(2).unsqueeze(-1)  # (B, C, N, 1)
        # eigenvalues at rounding level are treated as zero (minimum-norm least squares)
        self.cutoff = N * torch.finfo(G.dtype).eps * self.eig[..., -1:].clamp_min(0)
        self.out_shape, self.dtype = (*y.shape[:2], *A_op.in_shape), y.dtype

    def __call__(self, lam: float) -> torch.Tensor:
        """The solution for ``lam >= 0`` (0: least squares), (B, C, h, w) in ``y``'s dtype (the
        operator's for integer ``y``)."""
        check_positive(lam, "lam", strict=False)
        d = self.eig + lam * self.mean_eig[..., None]
        inv = torch.where(d > self.cutoff, 1 / torch.where(d > self.cutoff, d, 1.0), 0.0)
        f = self.V @ (inv[..., None] * self.Vtb)
        return f.squeeze(-1).reshape(self.out_shape).to(self.dtype)


def least_squares(
    A_op: LinearOperator,
    y: torch.Tensor,
    weights: torch.Tensor | None = None,
    differencing: bool = True,
    background: int | None = None,
) -> torch.Tensor:
    """Unconstrained ``argmin 1/2 ||W D (A f - y)||^2`` (eq. 11 with ``lam = 0``), (B, C, h, w).

    Closed form from the N x N Gram in float64 (:class:`NormalEquations`; minimum norm when singular).
    ``differencing=False`` gives the pseudo-inverse estimate ``A^+ y`` of §4.2. For several
    baselines of one problem build :class:`NormalEquations` once.
    """
    return NormalEquations(A_op, y, weights, differencing, background)(0.0)


def tikhonov(
    A_op: LinearOperator,
    y: torch.Tensor,
    lam: float,
    *,
    weights: torch.Tensor | None = None,
    differencing: bool = True,
    background: int | None = None,
) -> torch.Tensor:
    """``argmin 1/2 ||W D (A f - y)||^2 + mu/2 ||f||^2`` with ``mu = lam * trace(K^T K) / N``.

    ``K = W D A``; ``lam`` is relative to the mean eigenvalue of ``K^T K`` (exposure- and
    scale-invariant). Closed form in float64, (B, C, h, w) in ``y``'s dtype; no box. For a grid of
    ``lam`` build :class:`NormalEquations` once (one Gram for all).
    """
    check_positive(lam, "lam", strict=False)
    return NormalEquations(A_op, y, weights, differencing, background)(lam)


def fit_scale(
    A_op: LinearOperator,
    scene: torch.Tensor,
    y: torch.Tensor,
    weights: torch.Tensor | None = None,
    differencing: bool = True,
    background: int | None = None,
    nuisance: torch.Tensor | None = None,
) -> torch.Tensor:
    """Gain ``k`` (B, C) per photo and channel of a scene in unknown units (a ground truth shown on
    a display, an image file): the least-squares ``argmin_k ||W D (A (k f) - y)||^2`` of
    :func:`tv_fista`'s data term, with its smooth ``background`` and ``nuisance`` images free.
    ``k f`` is then in the units a reconstruction of ``y`` has, whatever bias a regularizer gives it.

    Args:
        A_op, y, weights, differencing, background, nuisance: as in :func:`tv_fista`.
        scene: (B | 1, C, h, w).

    Example:
        >>> from torchperiscope.operators import Dense
        >>> gen = torch.Generator().manual_seed(0)
        >>> op = Dense(torch.rand(13 * 11, 7 * 5, generator=gen, dtype=torch.float64), (13, 11), (7, 5))
        >>> f = torch.rand(1, 3, 7, 5, generator=gen, dtype=torch.float64)
        >>> y = op.apply(f * torch.tensor([2.0, 3.0, 4.0])[:, None, None]) + 5.0
        >>> fit_scale(op, f, y, background=0).round(decimals=9).tolist()
        [[2.0, 3.0, 4.0]]
    """
    y = _real_data(A_op, y)
    prob = _build(A_op, y, 0.0, weights, differencing, False, 1, background, nuisance)
    check_shape(scene, ["*", y.shape[1], *A_op.in_shape], "scene")
    check_batch(scene, y.shape[0], "scene")
    check_finite(scene, "scene")
    u = prob.K.apply(scene.to(device=prob.z.device, dtype=prob.z.dtype)).expand_as(prob.z)
    den = u.double().square().flatten(2).sum(-1)
    if bool((den == 0).any()):
        raise PeriscopeError(
            "scene: gives zero (weighted, differenced) data in some channel, so it has no scale"
        )
    return (u.double() * prob.z.double()).flatten(2).sum(-1) / den


def select_lambda(
    solve: Callable[[float], torch.Tensor],
    truth: torch.Tensor,
    lams: Sequence[float] | None = None,
) -> tuple[float, torch.Tensor, list[float]]:
    """Pick the ``lam`` of a log grid whose ``solve(lam)`` is closest to ``truth`` (for reports).

    Args:
        solve: ``lam -> f`` (B, C, h, w), e.g. ``NormalEquations(A, y)`` (one Gram for the grid).
        truth: ground-truth scene, shape of ``f``.
        lams: grid, default ``10 ** (-6, -5.5, ..., 1)``.

    Returns:
        ``(best_lam, best_f, mse)``: mean squared errors over the grid (min MSE = max PSNR). A
        ``lam`` whose solution is not finite (MSE NaN or Inf) is skipped with a warning; if all are,
        PeriscopeError.
    """
    grid = [10.0**e for e in torch.arange(-6, 1.01, 0.5).tolist()] if lams is None else list(lams)
    if not grid:
        raise PeriscopeError("lams: expected a non-empty grid, got []")
    check_shape(truth, ["B", "C", "h", "w"], "truth")
    check_finite(truth, "truth")
    best, mse, bad = None, [], []
    for lam in grid:
        f = solve(lam)
        if f.shape != truth.shape:
            raise PeriscopeError(
                f"truth: expected the shape {tuple(f.shape)} of the solutions, got {tuple(truth.shape)}"
            )
        mse.append(float((f.double() - truth.double()).square().mean()))
        if not math.isfinite(mse[-1]):
            bad.append(lam)
        elif best is None or mse[-1] < best[2]:
            best = (lam, f, mse[-1])
    if best is None:
        raise PeriscopeError(f"solve: gave non-finite solutions for every lam of {grid}")
    if bad:
        warnings.warn(f"select_lambda: skipped lam = {bad}, whose solutions are not finite", stacklevel=2)
    return best[0], best[1], mse


class UnrolledTVFISTA(nn.Module):
    """``n_iter`` FISTA iterations on eq. 11 as a differentiable network.

    Gradients flow to the photo, to the tensors inside ``A_op`` (e.g. ``Dense(A(theta))``) and to
    ``lam``; the problem and the normalization of ``lam`` are those of :func:`tv_fista`. The TV prox
    is unrolled with ``inner_iter`` FGP iterations, its dual warm-started across iterations.

    Args:
        n_iter: unrolled FISTA iterations.
        lam: initial normalized TV weight (> 0); learnable (log-parametrized) if ``learn_lam``.
        learn_step: learn one positive step per iteration, ``exp(rho_k) / (1.05 L)`` with
            ``rho_k = 0`` at initialization (``L = ||W D A||^2`` per forward, by power iteration,
            differentiable).
        inner_iter: FGP iterations per prox.
        differencing, lower, upper, background: as in :func:`tv_fista`.
        checkpoint: recompute each iteration in backward (``torch.utils.checkpoint``), so memory
            does not grow with ``n_iter``.
        gram: as in :func:`tv_fista` (``"auto"`` judged against ``n_iter``).
        sqnorm_rtol: relative tolerance of the power iteration for ``L``.

    Shapes: ``forward(A_op, y, weights=None, x0=None)``: photos (B, C, H, W) -> scenes (B, C, h, w).
    """

    def __init__(
        self,
        n_iter: int = 20,
        lam: float = 1e-2,
        *,
        learn_lam: bool = False,
        learn_step: bool = False,
        inner_iter: int = 5,
        differencing: bool = True,
        lower: float | None = 0.0,
        upper: float | None = None,
        checkpoint: bool = False,
        gram: bool | str = False,
        sqnorm_rtol: float = 1e-4,
        background: int | None = None,
    ):
        super().__init__()
        check_int(n_iter, "n_iter")
        check_int(inner_iter, "inner_iter")
        check_positive(lam, "lam")
        _check_box(lower, upper)
        log_lam = torch.tensor(math.log(lam), dtype=torch.float64)
        if learn_lam:
            self.log_lam = nn.Parameter(log_lam)
        else:
            self.register_buffer("log_lam", log_lam)
        self.log_step = nn.Parameter(torch.zeros(n_iter, dtype=torch.float64)) if learn_step else None
        self.n_iter, self.inner_iter = n_iter, inner_iter
        self.differencing, self.lower, self.upper = differencing, lower, upper
        self.checkpoint, self.gram, self.sqnorm_rtol = checkpoint, gram, sqnorm_rtol
        self.background = background

    def _step(
        self,
        prob: _Problem,
        f: torch.Tensor,
        f_prev: torch.Tensor,
        dual: torch.Tensor,
        s: torch.Tensor,
        c: float,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        y_ = f + c * (f - f_prev)
        g = prob.grad(prob.forward(y_))
        z, dual = prox_tv(
            y_ - s[..., None, None] * g, s * prob.lam_eff, self.lower, self.upper, self.inner_iter, dual
        )
        return z, f, dual

    def forward(
        self,
        A_op: LinearOperator,
        y: torch.Tensor,
        weights: torch.Tensor | None = None,
        x0: torch.Tensor | None = None,
    ) -> torch.Tensor:
        y = _real_data(A_op, y)
        lam = self.log_lam.exp().to(y.dtype)
        prob = _build(A_op, y, lam, weights, self.differencing, self.gram, self.n_iter, self.background)
        s0 = (1 / (_MARGIN * prob.lipschitz(self.sqnorm_rtol))).to(y.dtype)
        B, C = y.shape[:2]
        if x0 is None:
            f = torch.zeros(B, C, *A_op.in_shape, dtype=y.dtype, device=y.device)
        else:
            check_shape(x0, [B, C, *A_op.in_shape], "x0")
            check_finite(x0, "x0")
            f = x0.to(y.dtype)
        f_prev = f
        dual = torch.zeros(B, C, 2, *A_op.in_shape, dtype=y.dtype, device=y.device)
        step = partial(self._step, prob)
        tk, c = 1.0, 0.0  # FISTA: y_k = f_k + (t_{k-1} - 1) / t_k (f_k - f_{k-1}), t_0 = 1
        for k in range(self.n_iter):
            s = s0 if self.log_step is None else s0 * self.log_step[k].exp().to(y.dtype)
            if self.checkpoint and torch.is_grad_enabled():
                f, f_prev, dual = torch.utils.checkpoint.checkpoint(
                    step, f, f_prev, dual, s, c, use_reentrant=False
                )
            else:
                f, f_prev, dual = step(f, f_prev, dual, s, c)
            tk_new = (1 + math.sqrt(1 + 4 * tk * tk)) / 2
            tk, c = tk_new, (tk - 1) / tk_new
        return f

    def extra_repr(self) -> str:
        return (
            f"n_iter={self.n_iter}, lam={float(self.log_lam.exp()):.3g}, "
            f"learn_step={self.log_step is not None}, inner_iter={self.inner_iter}, "
            f"differencing={self.differencing}, background={self.background}, "
            f"box=({self.lower}, {self.upper}), "
            f"checkpoint={self.checkpoint}"
        )
