"""Occluder localization (paper §4.1, eq. 10) and joint occluder/scene refinement.

Everything here is batched over photographs (B, C, H, W) and over candidate poses, and works on
copies of the geometry at coarser *model* resolutions (a wall binned from the photo, a coarse scene,
few sources per patch), so no stage touches the working-resolution matrix.

**Data model.** Per photo ``b`` and colour channel ``c``: ``y = A(theta) f + b + n`` with a smooth
background ``b`` (ambient light, light from outside the scene rectangle) and white noise ``n``.
The data are optionally differenced (``D y``, eq. 11), masked (``valid``), and a low-order
polynomial background (``background`` = degree; 0 = a constant, None = none) is projected out of
data and model alike, so it is a free nuisance, not fitted by the scene: ``y~ = P T y``,
``K = P T A`` (``T`` = identity or ``D``, ``P`` the projector orthogonal to the background;
``nuisance`` wall images join the polynomial there; an ambient frame whose lamps may have
drifted is ``frame``, below).
Projecting out more than the constant also removes part of the shadow's own low-frequency signal:
on the Table 1 photo without ambient light the refined estimate is 0.9 mm off with degree 0 and
6 mm with degree 2, so use a background only when the room is lit (configs/ambient.yaml: degree 6
with ``method="profile"``).
With ``G = K^T K`` and ``z = K^T y~`` (both per candidate, ``N x N`` and ``N x C``):

* ``method="projection"`` -- eq. 10 as published: ``||U_K^T y~||^2`` with ``U_K`` the top-``K``
  left singular vectors of ``K`` (a randomized range finder or the eigendecomposition of ``G``),
  ``K`` fixed (``rank``) or the published rule ``K = min(#(s_i / s_1 > threshold), rank)``.
* ``method="evidence"`` (default) -- the log marginal likelihood of ``y~`` with ``f`` integrated
  out under a Gaussian smoothness prior (precision ``mu R``, ``R`` the scene's gradient Laplacian,
  ``mu = alpha`` times the mean diagonal of the unoccluded ``G``, the same for every candidate) and
  the noise variance profiled out per channel::

      score = -1/2 sum_c [ m log(RSS_c / m) + log det(G + mu R) ],
      RSS_c = ||y~_c||^2 - z_c^T (G + mu R)^{-1} z_c

  ``z^T (G + mu R)^{-1} z`` is eq. 10's squared projection norm, regularized; the log-determinant
  is the Occam factor that charges each candidate for the degrees of freedom it offers.
* ``method="profile"`` -- the same without the log-determinant: the scene and the noise variance
  maximized out (``RSS_c`` is the penalized least-squares misfit ``min_f ||y~_c - K f||^2 +
  mu f^T R f``), i.e. eq. 10's projection norm over the whole range of ``K``, regularized. The
  Occam factor is right only if the smoothness prior is; the shapes scene is not Gaussian-smooth,
  and once a free background (``background`` >= 2) has flattened the data term, the
  log-determinant's pose dependence moves the optimum: on the SBR 1 Table 1 photo (lamps),
  refined from the truth with ``background`` 4, evidence drifts 18 mm, profile 2.1 mm. Without
  ambient light the data term dominates and evidence is the better choice (Table 1).

**Photometry.** Without a background beyond the constant, much of the pose information is in
the radiometric falloff of the unoccluded light across the wall, so a smooth *multiplicative*
error -- lens vignetting, an unevenly white wall -- is read as occluder position: on Table 1's
photo, cos^4 vignetting of a camera 1.5 m from the wall (0.92 in the corners) moves the estimate
10 cm (a card near the scene casts a broad shadow that mimics the falloff; the fit is as good as at
the truth). Divide the camera's flat field out (:func:`torchperiscope.camera.flat_field`) or set
``gain`` (degree ``d``): a free wall gain ``1 + sum_k a_k x^i z^j`` (``1 <= i + j <= d``, per photo
and channel) multiplies each candidate's model, one Gauss-Newton step about its own scene fit.
That takes the falloff's information away, so a coarse scene grid then biases the depth (16^2:
+20 mm, 32^2: +5 mm on Table 1's photo) and the estimate is a centimetre off rather than a
millimetre, but it no longer depends on the photometry (experiments/mismatch.py).

**Drifting ambient light** (``frame``). After an ambient frame ``F`` (the same lamps, the scene
dark, noise of its own) is subtracted, lamps that dimmed or brightened by ``eps`` per channel leave
``eps F`` in ``y = photo - F``. ``F`` is noisy, and ``y`` holds its noise with the opposite sign, so
least squares with ``F`` as a free regressor fits that noise and is biased toward ``eps = -1``
(undoing the subtraction; with the frame's three channel images free in every channel, the own
channel's coefficient was -0.43 to -0.63 on configs/ambient_frame.yaml and the reduced chi-square
0.72). ``frame=`` profiles ``eps`` out by errors-in-variables (Deming) regression: with the true
frame free per pixel and ``Q`` the score's residual quadratic form, ``eps`` minimizes ``Q(y - eps F)
/ (1 + t (1 + eps)^2)`` (``t``: ``frame_noise``), a quadratic equation per candidate and channel,
and ``RSS_c = (1 + t) Q(y - eps F) / (1 + t (1 + eps)^2)`` with one more free parameter, ``eps``
within ``+-DRIFT_MAX`` (0.5): a frame whose light lies in the fitted background leaves nothing to
estimate ``eps`` from, and the unbounded optimum then runs off (1e9 on a constant frame); an
estimate on the bound says so. A free drift trades with the falloff like any smooth term: with it
free already in the search, the coarse models ended 48 mm off on ambient_frame.yaml, so the pipeline
searches the plain difference and profiles the drift out in the refinement.

The model's soft visibility integrates each shadow edge over the wall pixel (see
:mod:`torchperiscope.visibility`), as the binned photo does: with pixel-centre sampling the score
jumps whenever an edge crosses a pixel centre and its maximum lands pixels away from the truth.

The *contrast* (:class:`LocalizationResult`) compares the best first-grid candidate with the model
without an occluder: a log Bayes factor below 10 means the photo holds no usable shadow information.

**Search** (:func:`localize`): a grid over the search box, then grids of half the spacing around
the best point, one stage per soft width (annealed: the first, blurred model widens the true pose's
basin beyond the grid spacing), on a cheap model (:class:`SearchStage`); the last stage's estimate
is the maximum of a quadratic fitted to the best grid point's neighbours (sub-grid accuracy,
within one grid step of it). A soft width blurs the
model's shadows but not the photo; ``blur`` instead blurs the binned photo and the model alike
(with sharp shadows), which widens the basin without moving it (needed with the LCD's directional
emitter and smooth scenes: experiments/d11_localization.py).

**Refinement** (:func:`refine`): from the localization estimate, maximize the same score on
finer models through the soft visibility, annealing the soft width, with ``torch.optim.LBFGS`` on
the pose (scaled to millimetres), one optimizer per photo and start (``spread``: extra starts, the
best-scoring end kept). The objective, its gradient norm and the pose trajectory are recorded.
The scene is then recovered at the refined pose by TV-FISTA (eq. 11).

**Why the pose score is rippled.** Translating a planar occluder parallel to the wall by ``d``
casts the same shadows as shifting the scene by ``d D / (D - y)`` (``y`` the occluder's depth):
only the scene rectangle's edges, the radiometric falloff and the prior tell the two apart. A
piecewise-constant scene model can shift only by whole patches, so its score is a lattice of
optima one patch apart (mapped back: 11 mm in x and 8.6 mm in z for Table 1's card on a 16^2
scene), up to ~1700 log units deep under ambient light (experiments/ambient_localization.py).
Finer scenes shrink the lattice but flatten what is left once a free background has taken the
falloff's smooth part. The lattice is the grid's, not the photo's: with the scene free and its
placement free, a degree-6 background leaves a pose CRB of several centimetres along x and z
(:func:`torchperiscope.analysis.pose_crb`, experiments/ambient_crb.py), so under such a background
the estimate parallel to the wall follows the scene grid -- unless the scene is lit up to its
rectangle's edges: a shift of the scene then moves light across them, which the model, confined
to the rectangle, cannot follow, and the lattice neighbours score hundreds of log units lower
(:func:`shift_neighbours`; the rings scene at SBR 1: within 5 mm from one photo). A measured
ambient frame (:func:`torchperiscope.camera.subtract_ambient`) gives the information back
whatever the scene.

Example:
    >>> import torch
    >>> from torchperiscope.geometry import Geometry, ScenePlane, Wall
    >>> from torchperiscope.occluders import card
    >>> g = Geometry(ScenePlane((0.021, 0.429), (0.136, 0.4445), (9, 11)),
    ...              Wall(1.03, (0.521, 0.9582), (0.048, 0.4852), (21, 19)))
    >>> y = torch.rand(2, 3, 21, 19, dtype=torch.float64)
    >>> poses = torch.tensor([[0.52, 0.57, 0.30], [0.50, 0.55, 0.28]], dtype=torch.float64)
    >>> localization_score(y, g, card(0.05), poses).score.shape
    torch.Size([2, 2])
"""

from __future__ import annotations

import math
import sys
import time
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import torch
from tqdm import tqdm

from ._checks import (
    PeriscopeError,
    check_batch,
    check_finite,
    check_int,
    check_positive,
    check_range,
    check_shape,
)
from .geometry import Geometry, _resolution, area_resample
from .occluders import Occluder, check_pose
from .operators import Complement, div2d, edge_weights, gaussian_blur, grad2d, monomials, polynomial_basis
from .transport import Transport

__all__ = [
    "SearchStage",
    "default_stages",
    "ScoreResult",
    "localization_score",
    "gain_image",
    "LocalizationResult",
    "localize",
    "refinement_objective",
    "shift_neighbours",
    "emitter_scores",
    "RefinementResult",
    "refine",
    "OccluderLocalizer",
]

_ELEMENTS = 1 << 26  # float64 elements per chunk of candidate matrices (512 MiB)
# contrast below which an estimate is called unreliable: a log Bayes factor of 10 of the best first-grid
# candidate over the model without an occluder (evidence; a log likelihood ratio for profile), or their
# captured-fraction ratio (projection)
_LOW_CONTRAST = {"evidence": 10.0, "profile": 10.0, "projection": 1.02}


# ----------------------------------------------------------------------------------- data model
def _bin_masked(photo: torch.Tensor, valid: torch.Tensor | None, res: tuple[int, int]):
    """Area-bin photos (B, C, H0, W0) to ``res`` averaging valid pixels only; a coarse pixel is
    valid when every fine pixel under it is. Returns (y (B, C, H, W), w (B | 1, 1, H, W) 0/1)."""
    if valid is None:
        if tuple(photo.shape[-2:]) == tuple(res):
            return photo, torch.ones(1, 1, *res, dtype=photo.dtype, device=photo.device)
        return area_resample(photo, res), torch.ones(1, 1, *res, dtype=photo.dtype, device=photo.device)
    v = valid.to(photo.dtype)
    frac = area_resample(v, res)
    num = area_resample(photo * v, res)
    w = (frac >= 1 - 1e-9).to(photo.dtype)
    return torch.where(w > 0, num / frac.clamp_min(1e-300), torch.zeros_like(num)), w


def _scene_laplacian(h: int, w: int, dtype, device) -> torch.Tensor:
    """``grad2d^T grad2d`` on an (h, w) scene as a dense (N, N) matrix (Neumann boundary)."""
    N = h * w
    eye = torch.eye(N, dtype=dtype, device=device).reshape(N, h, w)
    return -div2d(grad2d(eye)).reshape(N, N)


def _t(X: torch.Tensor, w: torch.Tensor, differencing: bool, blur: float) -> torch.Tensor:
    """The data transform ``T`` on wall images (..., H, W) for the 0/1 mask ``w`` (H, W) -> (..., m):
    the valid pixels, blurred (sd ``blur`` pixels, :func:`gaussian_blur`; 0: not), then either the
    valid pixels again or the differences between valid pixels (``differencing``)."""
    if blur:
        X = gaussian_blur(X * w, blur)
    if not differencing:
        return (X * w).flatten(-2)
    return (grad2d(X) * edge_weights(w)).flatten(-3)


def _tT(Z: torch.Tensor, w: torch.Tensor, differencing: bool, blur: float) -> torch.Tensor:
    """``T^T`` of :func:`_t` on data-space vectors (..., m) -> wall images (..., H W)."""
    H, W = w.shape
    if not differencing:
        X = Z.reshape(*Z.shape[:-1], H, W) * w
    else:
        X = -div2d(Z.reshape(*Z.shape[:-1], 2, H, W) * edge_weights(w))
    if blur:
        X = gaussian_blur(X, blur) * w
    return X.flatten(-2)


@dataclass
class _Data:
    """Per-photo data of one model resolution: the transformed data and nuisance projector."""

    y: torch.Tensor  # (B, C, H, W) binned photos
    w: torch.Tensor  # (B | 1, 1, H, W) pixel validity 0/1
    ybar: torch.Tensor  # (B, C, M): T^T P T y (so that z = A^T ybar)
    U: torch.Tensor  # (B | 1, M, nb): T^T Q (so that Q^T T A = U^T A)
    yy: torch.Tensor  # (B, C) ||P T y||^2
    m: torch.Tensor  # (B | 1,) residual dimension (valid data rows minus nuisance columns)
    differencing: bool
    yt: torch.Tensor  # (B, C, m) P T y
    Q: list  # per mask: (m, nb) orthonormal nuisance basis in the data space
    blur: float = 0.0  # sd (model wall pixels) of the Gaussian blur of photo and model alike
    # with a drift frame the channels are (photo's C, then the frame's C), and ``cross`` (B, C) holds
    # (P T y_c) . (P T frame_c); ``frame_noise`` is the frame's noise variance over the photo's
    cross: torch.Tensor | None = None
    frame_noise: float = 1.0

    def _mask(self, b: int | None) -> torch.Tensor:
        return (self.w if b is None or self.w.shape[0] == 1 else self.w[b : b + 1])[0, 0]

    def t(self, X: torch.Tensor, b: int | None) -> torch.Tensor:
        """``T`` on wall images (..., H, W) of photo ``b``'s mask -> (..., m)."""
        return _t(X, self._mask(b), self.differencing, self.blur)

    def tT(self, Z: torch.Tensor, b: int | None) -> torch.Tensor:
        """``T^T`` on data-space vectors (..., m) of photo ``b``'s mask -> wall images (..., H W)."""
        return _tT(Z, self._mask(b), self.differencing, self.blur)

    def tt(self, X: torch.Tensor, b: int | None) -> torch.Tensor:
        """``T^T T`` on wall images (..., H, W) of photo ``b`` (None: the shared mask)."""
        w = self._mask(b)
        if self.blur:
            return self.tT(self.t(X, b), b).reshape(X.shape)
        if not self.differencing:
            return X * w
        we = edge_weights(w)
        return -div2d(grad2d(X) * (we * we))


def _prepare(
    photo,
    valid,
    wall_res,
    differencing: bool,
    background: int | None,
    nuisance=None,
    blur: float = 0.0,
    frame=None,
    frame_noise: float = 1.0,
) -> _Data:
    Cp = photo.shape[1]
    if frame is not None:  # scored as C more channels, paired with the photo's below
        frame = frame.to(dtype=photo.dtype, device=photo.device)
        photo = torch.cat([photo, frame.expand(photo.shape[0], -1, -1, -1)], 1)
    y, w = _bin_masked(photo, valid, wall_res)
    B, C, H, W = y.shape
    M = H * W
    if background is None:
        basis = torch.zeros(0, H, W, dtype=y.dtype, device=y.device)
    else:
        basis = polynomial_basis(H, W, int(background), not differencing, y.dtype, y.device)
    extra = None
    if nuisance is not None:  # (B | 1, K, H, W) at the model wall; one mask group per photo when B
        extra = area_resample(nuisance.to(y.dtype), (H, W))
        if extra.shape[0] > 1 and w.shape[0] == 1:
            w = w.expand(B, -1, -1, -1)
    Us, ms, ybars, yys, yts, Qs = [], [], [], [], [], []
    for b in range(w.shape[0]):
        wb = w[b, 0]
        basis_b = basis if extra is None else torch.cat([basis, extra[b if extra.shape[0] > 1 else 0]])
        t = lambda X, wb=wb: _t(X, wb, differencing, blur)  # noqa: E731
        tT = lambda Z, wb=wb: _tT(Z, wb, differencing, blur)  # noqa: E731
        rows = int((edge_weights(wb) > 0).sum()) if differencing else int((wb > 0).sum())
        if basis_b.shape[0]:  # the solver's nuisance projector, in the transformed data space
            tb = t(basis_b)  # (nb, m)
            Q = Complement(tb, tb.shape[1:]).Q  # (m, nb), dependent directions zeroed
            Q = Q[:, Q.abs().amax(0) > 0]
        else:
            Q = torch.zeros(
                t(torch.zeros(1, H, W, dtype=y.dtype, device=y.device)).shape[-1],
                0,
                dtype=y.dtype,
                device=y.device,
            )
        sel = range(B) if w.shape[0] == 1 else [b]
        ty = t(y[list(sel)])  # (b', C, m)
        ty = ty - (ty @ Q) @ Q.T
        ybars.append(tT(ty))
        yts.append(ty)
        Qs.append(Q)
        yys.append(ty.square().sum(-1))
        Us.append(tT(Q.T).T if Q.shape[1] else torch.zeros(M, 0, dtype=y.dtype, device=y.device))
        if rows - Q.shape[1] < 1:
            raise PeriscopeError(
                f"valid: {rows} valid data rows at the model wall ({H}, {W}) leave nothing once the "
                f"{Q.shape[1]} background / nuisance terms are fitted; fewer masked pixels, or a lower "
                "background degree"
            )
        ms.append(rows - Q.shape[1])
    yt = torch.cat(yts)
    return _Data(
        y,
        w,
        torch.cat(ybars),
        torch.stack(Us),
        torch.cat(yys),
        torch.tensor(ms, dtype=y.dtype, device=y.device),
        differencing,
        yt,
        Qs,
        float(blur),
        None if frame is None else (yt[:, :Cp] * yt[:, Cp:]).sum(-1),
        float(frame_noise),
    )


@dataclass(frozen=True)
class _Method:
    method: str = "evidence"
    alpha: float = 0.1
    rank: int = 10
    threshold: float | None = None
    oversample: int = 30
    power: int = 1
    seed: int = 0
    gain: int | None = None


def _check_method(method, alpha, rank, threshold, gain=None) -> _Method:
    if method not in _LOW_CONTRAST:
        raise PeriscopeError(f"method: expected one of {', '.join(map(repr, _LOW_CONTRAST))}, got {method!r}")
    check_positive(alpha, "alpha")
    check_int(rank, "rank")
    if threshold is not None and not 0 < float(threshold) < 1:
        raise PeriscopeError(f"threshold: expected a number in (0, 1) or None, got {threshold!r}")
    if check_int(gain, "gain", optional=True, what="a polynomial degree") is not None:
        if method == "projection":
            raise PeriscopeError(
                "gain: needs method 'evidence' or 'profile' (the projection score has no scene fit)"
            )
    return _Method(method, float(alpha), rank, threshold, gain=gain)


def _mu(T: Transport, data: _Data, R: torch.Tensor, alpha: float) -> torch.Tensor:
    """Prior precision scale: alpha * mean diagonal of the unoccluded G / mean diagonal of R, per
    mask group (independent of the candidate pose, so every candidate has the same prior)."""
    A0 = Transport.matrix(_free_transport(T))  # (1, M, N)
    H, W = T.geometry.wall.resolution
    out = []
    for b in range(data.w.shape[0]):
        X = A0[0].T.reshape(-1, H, W)
        d = (X * data.tt(X, b)).flatten(1).sum(1) - (A0[0].T @ data.U[b]).square().sum(1)
        out.append(alpha * d.mean() / R.diagonal().mean())
    return torch.stack(out)


def _free_transport(T: Transport) -> Transport:
    if not hasattr(T, "_free_cache"):
        T._free_cache = Transport(
            T.geometry,
            None,
            quadrature=T._setup.quad,
            emitter=T._setup.emitter,
            dtype=T.dtype,
            device=T._setup.xs.device,
        )
    return T._free_cache


class _Gram(torch.autograd.Function):
    """``X^T X`` (..., N, N) of X (..., M, N), symmetric to the bit, with the one-product
    backward ``X (dG + dG^T)`` (autograd's two products plus a sum cost 2x as much)."""

    @staticmethod
    def forward(ctx, X):
        ctx.save_for_backward(X)
        G = X.mT @ X
        return 0.5 * (G + G.mT)

    @staticmethod
    def backward(ctx, dG):
        (X,) = ctx.saved_tensors
        return X @ (dG + dG.mT)


def _scores_from_A(A, data: _Data, photos: Sequence[int], group: int | None, R, mu, meth: _Method):
    """Scores of candidate matrices A (P, M, N) for the photos ``photos`` (sharing mask ``group``).

    With a drift frame (``data.cross``) the data's 2 C channels are the photo's and the frame's, and
    each photo channel's drift ``eps`` is profiled out (:func:`_deming`): the scores are then of
    ``y - eps frame`` with the errors-in-variables residual.

    Returns (score (P, b', C), fraction (P, b'), gain coefficients (P, b', C, nq) or None, drift
    (P, b', C) or None)."""
    P, M, N = A.shape
    H, W = data.y.shape[-2:]
    gi = 0 if group is None or data.w.shape[0] == 1 else group
    if meth.method == "projection":
        return (*_projection(A, data, photos, group, meth), None, None)
    closed = A.requires_grad and torch.is_grad_enabled() and meth.gain is None
    if closed:  # score from the detached A, its gradient attached in closed form (_ScoreGradient)
        A_in, A = A, A.detach()
    if data.blur and not data.differencing:  # G = (T A)^T (T A): one blur per column
        G = _Gram.apply(data.t(A.mT.reshape(P, N, H, W), group).mT)
    elif data.differencing or data.blur:
        cols = A.mT.reshape(P * N, H, W)
        G = data.tt(cols, None if group is None else group).reshape(P, N, M) @ A  # (T^T T A)^T A
        G = 0.5 * (G + G.mT)
    else:  # T^T T = the 0/1 pixel mask: G = (w A)^T (w A), no transposed copies of A
        w = (data.w if group is None or data.w.shape[0] == 1 else data.w[group : group + 1])[0, 0]
        G = _Gram.apply(A if bool((w == 1).all()) else A * w.reshape(M, 1))  # (P, N, N)
    g0 = G.detach().diagonal(dim1=-2, dim2=-1).mean(-1)  # (P,) the scale of A^T A before the nuisance
    U = data.U[gi]
    if U.shape[1]:
        G = G - _Gram.apply(U.T @ A)  # (P, N, N), still exactly symmetric
    ybar = data.ybar[list(photos)]  # (b', C, M)
    bp, C = ybar.shape[:2]
    z = A.mT @ ybar.reshape(bp * C, M).T  # (P, N, b' C)
    yy = data.yy[list(photos)].reshape(bp * C)
    Gr = G + mu[gi] * R
    L, info = torch.linalg.cholesky_ex(Gr)
    # Numerically semidefinite (degenerate poses; a high-degree background that absorbs nearly all of
    # a smooth A, where G = A^T A - (U^T A)^T (U^T A) keeps only rounding error of the larger A^T A):
    # a ridge at that rounding level, relative to A^T A's own scale, never to what is left of it.
    for jitter in (1e-10, 1e-8):
        if not bool((info != 0).any()):
            break
        eye = torch.eye(N, dtype=A.dtype, device=A.device)
        L, info = torch.linalg.cholesky_ex(Gr + jitter * g0[:, None, None] * eye)
    if bool((info != 0).any()):
        raise PeriscopeError(
            f"localization: the scene model is singular at {int((info != 0).sum())} candidate pose(s) "
            f"even with a ridge; lower the background degree or the scene resolution"
        )
    x = torch.cholesky_solve(z, L)
    cap = (z * x).sum(1)  # (P, b' C)
    rss = yy[None] - cap
    m = data.m[gi]
    a = eps = None
    scale = 1.0  # d rss / d (the residual's own rss): the errors-in-variables weight with a drift frame
    if data.cross is not None:  # channels (photo's C, frame's C): the drift profiled out per channel
        C = C // 2
        xs, caps = x.reshape(P, N, bp, 2, C), cap.reshape(P, bp, 2, C)
        yy = yy.reshape(bp, 2, C)
        cross = data.cross[list(photos)] - (z.reshape(P, N, bp, 2, C)[..., 0, :] * xs[..., 1, :]).sum(1)
        eps, rss, scale = _deming(yy[:, 0] - caps[:, :, 0], cross, yy[:, 1] - caps[:, :, 1], data.frame_noise)
        rss, scale = rss.reshape(P, bp * C), scale.reshape(P, bp * C)
        cap, yy, m = caps[:, :, 0].reshape(P, bp * C), yy[:, 0].reshape(bp * C), m - 1
        x = (xs[..., 0, :] - eps[:, None] * xs[..., 1, :]).reshape(P, N, bp * C)
        ybar = ybar.reshape(bp, 2, C, M)
        ybar = ybar[None, :, 0] - eps[..., None] * ybar[None, :, 1]  # (P, b', C, M)
    if meth.gain is not None:
        drop, a = _gain_capture(A, x, L, data, photos, group, meth.gain)
        rss, m = rss - drop, m - a.shape[-1]
    floor = 1e-300 + 1e-14 * yy[None]
    live = rss > floor  # where the floor holds, no gradient
    rss = rss.clamp_min(floor)
    logdet = 2 * torch.log(L.diagonal(dim1=-2, dim2=-1)).sum(-1)  # (P,)
    occam = logdet[:, None] if meth.method == "evidence" else 0.0
    score = -0.5 * (m * torch.log(rss / m) + occam)
    frac = cap.reshape(P, bp, C).sum(-1) / yy.reshape(bp, C).sum(-1).clamp_min(1e-300)
    if closed:
        weight = torch.where(live, scale * m / rss, 0.0)
        args = (x, weight, L, meth.method == "evidence", ybar.reshape(*ybar.shape[:-3], bp * C, M))
        score = _ScoreGradient.apply(A_in, score, *args, data, group)
    gain_coef = None if a is None else a.reshape(P, bp, C, -1)
    return score.reshape(P, bp, C), frac, gain_coef, eps


DRIFT_MAX = 0.5  # the drift's bound: lamps 0.5-1.5 times as bright in the photo as in the frame


def _deming(a, b, c, t: float):
    """Errors-in-variables drift of a noisy regressor: with ``a = Q(y, y)``, ``b = Q(y, F)``, ``c =
    Q(F, F)`` the residual quadratic forms of data ``y`` and a frame ``F`` (white noise of variance
    ``t`` times the data's, the true frame free per pixel), the drift ``eps`` minimizing ``Q(y - eps
    F) / (1 + t (1 + eps)^2)`` (Deming regression; a root of a quadratic), that residual scaled to
    ``a`` at ``eps = 0`` (``rss = (1 + t) Q(y - eps F) / (1 + t (1 + eps)^2)``) and the factor
    ``(1 + t) / (1 + t (1 + eps)^2)`` of ``d rss`` over ``d Q(y - eps F)`` at fixed ``eps``.
    Least squares (``b / c``) instead fits the frame's noise, which ``y = photo - frame`` holds with
    the opposite sign, and is biased toward -1. All (...) tensors.

    ``eps`` is kept within ``[-DRIFT_MAX, DRIFT_MAX]``: where the frame's residual ``c`` is
    little more than its noise (its light lies in the fitted background, or the frame is zero),
    the objective falls toward ``c / t`` as ``|eps| -> inf`` whatever the scene fit, and the
    unbounded minimizer runs off (to 1e9 on a constant frame); such an estimate ends on the bound.
    The stationary points are the roots of ``qa eps^2 + qb eps + qc`` in the cancellation-free
    form (``qa -> 0`` as ``t -> 0`` or ``b + c -> 0``)."""
    qa, qb, qc = t * (b + c), c * (1 + t) - a * t, -(a * t + b * (1 + t))
    disc = (qb.square() - 4 * qa * qc).clamp_min(0).sqrt()
    q = -0.5 * (qb + torch.where(qb < 0, -disc, disc))
    tiny = torch.finfo(a.dtype).tiny
    safe = lambda d: torch.where(d.abs() > tiny, d, tiny)  # noqa: E731 (an out-of-range root is dropped)
    bound = torch.full_like(a, DRIFT_MAX)
    roots = torch.stack([q / safe(qa), qc / safe(q), -bound, bound]).clamp(-DRIFT_MAX, DRIFT_MAX)
    obj = (a - 2 * b * roots + c * roots.square()) / (1 + t * (1 + roots).square())
    k = obj.argmin(0, keepdim=True)
    eps, best = roots.gather(0, k)[0], obj.gather(0, k)[0]
    return eps, (1 + t) * best, (1 + t) / (1 + t * (1 + eps).square())


def _normal(X: torch.Tensor, data: _Data, group: int | None) -> torch.Tensor:
    """``S X`` for wall-space columns X (P, M, K), ``S = T^T T - U U^T`` the data's normal operator
    with the nuisance projected out, so that ``G = A^T S A`` (as :func:`_scores_from_A` forms it)."""
    P, M, K = X.shape
    H, W = data.y.shape[-2:]
    if data.differencing or data.blur:
        SX = data.tt(X.mT.reshape(P * K, H, W), group).reshape(P, K, M).mT
    else:
        SX = X * data._mask(group).reshape(M, 1)
    U = data.U[0 if group is None or data.w.shape[0] == 1 else group]
    return SX - U @ (U.T @ X) if U.shape[1] else SX


class _ScoreGradient(torch.autograd.Function):
    """The evidence / profile score (P, b' C) of :func:`_scores_from_A`, computed without autograd,
    with its gradient in A in closed form. By the envelope theorem (the scene fit ``x`` is optimal)
    ``d RSS_c / dA = -2 (ybar_c - S A x_c) x_c^T`` and ``d log det(G + mu R) / dA = 2 S A (G + mu
    R)^{-1}``, so the backward costs one product with ``(G + mu R)^{-1}`` (evidence) or none
    (profile), not autograd's passes through the Gram, the Cholesky factor and its solves (about 2x
    the forward at 48^2 x 63^2)."""

    @staticmethod
    def forward(ctx, A, score, x, m_over_rss, L, evidence, ybar, data, group):
        ctx.save_for_backward(A, x, m_over_rss, L, ybar)
        ctx.evidence, ctx.data, ctx.group = evidence, data, group
        return score.clone()

    @staticmethod
    def backward(ctx, g):
        A, x, m_over_rss, L, ybar = ctx.saved_tensors
        a = g * m_over_rss  # (P, b' C): the weight of each channel's misfit gradient
        data_t = ybar.mT if ybar.ndim == 3 else ybar.T  # (P | , M, b' C): per candidate with a drift
        residual = data_t - _normal(A @ x, ctx.data, ctx.group)  # (P, M, b' C)
        dA = residual @ (x * a[:, None, :]).mT
        if ctx.evidence:
            dA = dA - _normal(A @ torch.cholesky_inverse(L), ctx.data, ctx.group) * g.sum(-1)[:, None, None]
        return dA, None, None, None, None, None, None, None, None


def _gain_capture(A, x, L, data: _Data, photos, group, degree: int):
    """What a free smooth wall gain ``1 + sum_k a_k q_k`` (monomials of degree 1..``degree``, per
    photo and channel) multiplying each candidate's model removes from its residual sum of squares.

    The model ``g * (A f)`` is bilinear; this is one Gauss-Newton step from ``g = 1`` about the
    candidate's own scene fit ``x``: the columns ``q_k * (A x)`` join ``K`` with free amplitudes
    (exact to first order in ``a``, i.e. for gains within some per cent of 1), eliminated by their
    Schur complement against the prior-regularized scene. Returns (drop (P, b' C), the gain
    coefficients (P, b' C, nq) in :func:`polynomial_basis` order)."""
    P, M, N = A.shape
    H, W = data.y.shape[-2:]
    gi = 0 if group is None or data.w.shape[0] == 1 else group
    q = polynomial_basis(H, W, degree, False, A.dtype, A.device)  # (nq, H, W)
    Q = data.Q[gi]
    model = (A @ x).mT.reshape(P, -1, 1, H, W)  # (P, b' C, 1, H, W): each fit's wall image
    cols = data.t(torch.cat([model, model * q], 2), group)  # (P, b' C, 1 + nq, m)
    if Q.shape[1]:
        cols = cols - (cols @ Q) @ Q.T
    fit, Nq = cols[:, :, 0], cols[:, :, 1:]
    yt = data.yt[list(photos)]
    r = yt.reshape(1, -1, yt.shape[-1]) - fit  # (P, b' C, m) the scene fit's residual
    NK = data.tT(Nq, group) @ A[:, None]  # (P, b' C, nq, N) = N^T K
    S = Nq @ Nq.mT - NK @ torch.cholesky_solve(NK.mT, L[:, None])  # (P, b' C, nq, nq)
    b = (Nq @ r[..., None])[..., 0]  # (P, b' C, nq)
    # a ridge at rounding level: a gain direction that the scene or a nuisance already spans
    ridge = 1e-12 * S.diagonal(dim1=-2, dim2=-1).mean(-1).clamp_min(1e-300)[..., None, None]
    a = torch.linalg.solve(S + ridge * torch.eye(S.shape[-1], dtype=S.dtype, device=S.device), b[..., None])[
        ..., 0
    ]
    return (b * a).sum(-1), a


def _projection(A, data: _Data, photos, group, meth: _Method):
    """Eq. 10: captured energy ``||U_K^T y~||^2`` of the top-``K`` left singular vectors of
    ``K = P T A`` (exact for small problems, a randomized range finder otherwise)."""
    P, M, N = A.shape
    H, W = data.y.shape[-2:]
    gi = 0 if group is None or data.w.shape[0] == 1 else group
    Kp = data.t(A.mT.reshape(P, N, H, W), None if group is None else group).mT  # (P, m, N)
    Q = data.Q[gi]
    if Q.shape[1]:
        Kp = Kp - Q @ (Q.T @ Kp)
    yt = data.yt[list(photos)]  # (b', C, m)
    bp, C, m = yt.shape
    Y = yt.reshape(bp * C, m).T  # (m, b' C)
    rank = min(meth.rank, N)
    ell = min(N, rank + meth.oversample)
    if meth.threshold is None and rank >= N:  # the whole range of K: QR, no squared condition number
        Qa = torch.linalg.qr(Kp).Q
        cap = (Qa.mT @ Y).square().sum(1)
    else:
        if ell >= N or N <= 2 * ell:  # exact: eigendecomposition of the Gram
            Ub, Qy = None, None
            ev, V = torch.linalg.eigh(Kp.mT @ Kp)
            ev, V = ev.flip(-1).clamp_min(0), V.flip(-1)
            s = ev.sqrt()
            proj = (V.mT @ (Kp.mT @ Y)) / s.clamp_min(s[:, :1] * 1e-12).clamp_min(1e-300)[..., None]
        else:  # randomized range finder with common random numbers (the same sketch for every pose)
            gen = torch.Generator(device="cpu").manual_seed(meth.seed)
            omega = torch.randn(N, ell, generator=gen, dtype=A.dtype).to(A.device)
            Yr = Kp @ omega
            for _ in range(meth.power):
                Yr = Kp @ (Kp.mT @ torch.linalg.qr(Yr).Q)
            Qy = torch.linalg.qr(Yr).Q  # (P, m, ell)
            Bm = Qy.mT @ Kp  # (P, ell, N)
            ev, Ub = torch.linalg.eigh(Bm @ Bm.mT)
            ev, Ub = ev.flip(-1).clamp_min(0), Ub.flip(-1)
            s = ev.sqrt()
            proj = Ub.mT @ (Qy.mT @ Y)  # (P, ell, b' C)
        k = torch.full((P,), rank, device=A.device)
        if meth.threshold is not None:
            k = (s / s[:, :1].clamp_min(1e-300) > meth.threshold).sum(-1).clamp(1, rank)
        keep = (torch.arange(proj.shape[1], device=A.device)[None] < k[:, None]).to(A.dtype)
        cap = (proj.square() * keep[..., None]).sum(1)
    yy = data.yy[list(photos)].reshape(bp, C)
    frac = cap.reshape(P, bp, C).sum(-1) / yy.sum(-1).clamp_min(1e-300)
    return cap.reshape(P, bp, C), frac


@dataclass
class ScoreResult:
    """Scores of candidate poses: ``score`` (B, P) (the sum over channels, higher is better),
    ``channel`` (B, P, C), ``fraction`` (B, P) captured fraction in [0, 1], ``shadow`` (P,) or
    (B, P) relative shadow energy of each candidate (0: its shadow misses the field of view);
    ``free`` (B,) and ``free_fraction`` (B,): the same for the model without an occluder;
    ``gain`` (B, P, C, nq): with a free wall gain, its fitted coefficients per candidate
    (:func:`gain_image` turns them into the gain), else None; ``drift`` (B, P, C): with a drift
    ``frame``, each candidate's estimate of it (the photo's ambient light ``1 + drift`` times the
    frame's), else None."""

    score: torch.Tensor
    channel: torch.Tensor
    fraction: torch.Tensor
    shadow: torch.Tensor
    free: torch.Tensor
    free_fraction: torch.Tensor
    gain: torch.Tensor | None = None
    drift: torch.Tensor | None = None


def _check_valid(valid, photo: torch.Tensor, B: int) -> None:
    """``valid``: None or (B | 1, 1, H, W) like ``photo`` (B, C, H, W)."""
    if valid is not None:
        check_shape(valid, ["*", 1, *photo.shape[-2:]], "valid")
        check_batch(valid, B, "valid")
        if valid.dtype != torch.bool and not bool(((valid == 0) | (valid == 1)).all()):
            raise PeriscopeError("valid: expected a bool or 0/1 mask, got other values")
        if not bool(valid.flatten(1).any(1).all()):
            raise PeriscopeError("valid: a photo has no valid pixel")


def _check_photo(photo: torch.Tensor) -> dict:
    """Photos (B, C, H, W) to localize from: finite, with a positive mean in every channel (linear
    radiance; a photo minus its ambient frame is negative in places, never on average)."""
    b = check_shape(photo, ["B", "C", "H", "W"], "photo")
    check_finite(photo, "photo")
    mean = photo.double().mean((-2, -1))
    if bool((mean <= 0).any()):
        raise PeriscopeError(
            f"photo: expected linear radiance with a positive mean in every channel, got channel "
            f"means {[[float(f'{v:.3g}') for v in row] for row in mean.tolist()]}"
        )
    return b


_PHOTO_ENTRIES = ("data", "mu", "free_score")  # cache entries of localization_score that depend on the photo


def localization_score(
    photo: torch.Tensor,
    geometry: Geometry,
    occluder: Occluder,
    poses: torch.Tensor,
    *,
    valid: torch.Tensor | None = None,
    method: str = "evidence",
    differencing: bool = False,
    background: int | None = 0,
    nuisance: torch.Tensor | None = None,
    frame: torch.Tensor | None = None,
    frame_noise: float = 1.0,
    gain: int | None = None,
    alpha: float = 0.1,
    rank: int = 10,
    threshold: float | None = None,
    quadrature: int = 2,
    visibility: str = "soft",
    width: float = 0.5,
    emitter=(0.0, 0.0),
    blur: float = 0.0,
    chunk: int | None = None,
    progress=None,
    _cache: dict | None = None,
) -> ScoreResult:
    """Subspace-projection scores (eq. 10; see the module docs) of candidate occluder poses.

    Args:
        photo: (B, C, H0, W0) linear photos of the wall; area-binned to ``geometry.wall.resolution``.
        geometry: the *model* geometry (its scene and wall resolutions are the model's).
        occluder: the occluder shape.
        poses: (P, 3|6) candidates shared by all photos, or (B, P, 3|6) per photo.
        valid: optional (B | 1, 1, H0, W0) pixel validity (bool or 0/1); invalid pixels are excluded.
        method: ``"evidence"`` (default), ``"profile"`` (evidence without the Occam factor) or
            ``"projection"`` (eq. 10 with top-``rank`` vectors,
            or the published rule when ``threshold`` is given).
        differencing: score ``D y`` against ``D A`` (eq. 11's differencing) instead of ``y``.
        background: degree of the polynomial background projected out (None: none).
        nuisance: optional (B | 1, K, H0, W0) wall images at the photo's resolution with free
            coefficients per photo and channel, projected out with the background (light
            of a known shape; a noisy ambient frame's drift is ``frame``'s, not this).
        frame: optional (B | 1, C, H0, W0) ambient frame that was subtracted from ``photo`` (the same
            camera and exposure, the hidden scene dark), for lights that dimmed or brightened
            between the two: each candidate's drift ``eps`` per photo and channel (the photo's
            ambient light ``1 + eps`` times the frame's) is profiled out by errors-in-variables
            (Deming) regression, the frame being as noisy as the photo times ``frame_noise`` (noise
            variance ratio: 1 for one exposure, 1 / n for the mean of n). Scores are then of
            ``photo - eps frame``; ``ScoreResult.drift`` holds eps. Not with ``gain`` or
            ``"projection"``.
        gain: degree of a free smooth wall gain ``1 + sum_k a_k x^i z^j`` (``1 <= i + j <= gain``,
            per photo and channel) multiplying the model (lens vignetting, uneven wall albedo; None:
            the photo's photometry is trusted). See the module docs for what it costs.
        alpha: prior precision relative to the data (evidence), > 0.
        quadrature, visibility, width, emitter: transport model (``width`` in model wall pixels).
        blur: sd (model wall pixels) of a Gaussian blur applied to the binned photo and to the
            model alike (0: none), a search surrogate: its pixels are scored as if independent.
        chunk: candidates per batch (default: bounded memory).
        progress: optional callable ``progress(done, total)``, called before the first batch and
            after each one with the candidate scorings done so far and in all (``P``, or ``B * P``
            for per-photo poses or masks).

    Returns:
        :class:`ScoreResult` with ``score`` (B, P).
    """
    meth = _check_method(method, alpha, rank, threshold, gain)
    blur = check_positive(blur, "blur", strict=False)
    if not isinstance(geometry, Geometry):
        raise PeriscopeError(f"geometry: expected a Geometry, got {type(geometry).__name__}")
    _check_occluder(occluder)
    B = check_shape(photo, ["B", "C", "H", "W"], "photo")["B"]
    check_finite(photo, "photo")
    H, W = geometry.wall.resolution
    if photo.shape[-2] < H or photo.shape[-1] < W:
        raise PeriscopeError(
            f"photo: expected at least the model wall's {H} x {W} pixels (it is binned down, never "
            f"up), got {photo.shape[-2]} x {photo.shape[-1]}"
        )
    _check_valid(valid, photo, B)
    check_int(background, "background", 0, optional=True, what="a polynomial degree")
    check_int(chunk, "chunk", optional=True)
    if progress is not None and not callable(progress):
        raise PeriscopeError(f"progress: expected a callable (done, total) or None, got {progress!r}")
    poses = torch.as_tensor(poses, dtype=torch.float64) if not isinstance(poses, torch.Tensor) else poses
    if poses.ndim not in (2, 3):
        raise PeriscopeError(f"poses: expected (P, 3|6) or ({B}, P, 3|6), got {tuple(poses.shape)}")
    shared = poses.ndim == 2
    P = poses.shape[-2]
    flat = check_pose(poses.reshape(-1, poses.shape[-1]).to(torch.float64), "poses")
    if not shared and poses.shape[0] != B:
        raise PeriscopeError(f"poses: expected (P, 3) or ({B}, P, 3), got {tuple(poses.shape)}")
    cache = {} if _cache is None else _cache  # its _PHOTO_ENTRIES belong to this photo batch
    photo = photo.to(torch.float64)
    if nuisance is not None:
        check_shape(nuisance, ["*", "K", *photo.shape[-2:]], "nuisance")
        check_finite(nuisance, "nuisance")
        check_batch(nuisance, B, "nuisance")
    if frame is not None:
        check_shape(frame, ["*", photo.shape[1], *photo.shape[-2:]], "frame")
        check_finite(frame, "frame")
        check_batch(frame, B, "frame")
        frame_noise = check_positive(frame_noise, "frame_noise")
        if gain is not None or meth.method == "projection":
            raise PeriscopeError(
                "frame: a drift frame is profiled out by the evidence and profile scores without a "
                f"wall gain (got method={method!r}, gain={gain!r})"
            )
    drift_key = None if frame is None else float(frame_noise)
    key = ("data", geometry, differencing, background, nuisance is not None, blur, drift_key)
    if key not in cache:
        wall_res = geometry.wall.resolution
        cache[key] = _prepare(
            photo, valid, wall_res, differencing, background, nuisance, blur, frame, frame_noise
        )
    data = cache[key]
    tkey = ("T", geometry, quadrature, visibility, float(width), tuple(emitter), id(occluder))
    if tkey not in cache:
        cache[tkey] = Transport(
            geometry,
            occluder,
            quadrature=quadrature,
            visibility=visibility,
            width=width,
            emitter=emitter,
            dtype=torch.float64,
            device=photo.device,
        )
    T = cache[tkey]
    h, w = geometry.scene.resolution
    rkey = ("R", h, w)
    if rkey not in cache:
        cache[rkey] = _scene_laplacian(h, w, torch.float64, photo.device)
    R = cache[rkey]
    mu = None
    if meth.method != "projection":
        mkey = (
            "mu",
            geometry,
            differencing,
            background,
            nuisance is not None,
            drift_key,
            quadrature,
            meth.alpha,
            tuple(emitter),
            blur,
        )
        if mkey not in cache:
            cache[mkey] = _mu(T, data, R, meth.alpha)
        mu = cache[mkey]
    fkey = ("free", geometry, quadrature, tuple(emitter))
    if fkey not in cache:
        cache[fkey] = _free_transport(T).matrix()[0]
    A0 = cache[fkey]
    M, N = geometry.M, geometry.N
    C = photo.shape[1]
    ng = 0 if gain is None else (gain + 1) * (gain + 2) // 2
    chunk = chunk or max(1, _ELEMENTS // (3 * M * N + 2 * N * N + 2 * B * C * ng * (2 * M + N)))
    score = torch.empty(B, P, C, dtype=torch.float64, device=photo.device)
    frac = torch.empty(B, P, dtype=torch.float64, device=photo.device)
    coef = None if gain is None else torch.empty(B, P, C, ng - 1, dtype=torch.float64, device=photo.device)
    drift = None if frame is None else torch.empty(B, P, C, dtype=torch.float64, device=photo.device)
    shadow = torch.empty(flat.shape[0], dtype=torch.float64, device=photo.device)
    per_mask = data.w.shape[0] > 1
    if shared and not per_mask:
        groups = [(list(range(B)), slice(0, P), None)]
    elif shared:
        groups = [([b], slice(0, P), b) for b in range(B)]
    else:
        groups = [([b], slice(b * P, (b + 1) * P), b if per_mask else None) for b in range(B)]
    done = {}
    scored, total = 0, sum(sl.stop - sl.start for _, sl, _ in groups)
    if progress is not None:
        progress(0, total)
    for photos, sl, grp in groups:
        idx = range(sl.start, sl.stop)
        for c0 in range(0, len(idx), chunk):
            rows = list(idx[c0 : c0 + chunk])
            A = T.matrix(flat[rows])
            if rows[0] not in done:
                sh = torch.cdist(  # ||A0 - A|| without materializing the difference
                    A.detach().reshape(1, len(rows), M * N),
                    A0.reshape(1, 1, M * N),
                    compute_mode="donot_use_mm_for_euclid_dist",
                )[0, :, 0] / A0.norm().clamp_min(1e-300)
                shadow[rows] = sh
                done.update(dict.fromkeys(rows))
            s, fr, a, e = _scores_from_A(A, data, photos, grp, R, mu, meth)
            p0 = rows[0] - sl.start
            score[photos, p0 : p0 + len(rows)] = s.transpose(0, 1)
            frac[photos, p0 : p0 + len(rows)] = fr.T
            if a is not None:
                coef[photos, p0 : p0 + len(rows)] = a.transpose(0, 1)
            if e is not None:
                drift[photos, p0 : p0 + len(rows)] = e.detach().transpose(0, 1)
            if progress is not None:
                scored += len(rows)
                progress(scored, total)
    shadow = shadow if shared else shadow.reshape(B, P)
    zkey = ("free_score", key, fkey, meth)  # the model without an occluder: once per photo batch
    if zkey not in cache:
        free = torch.empty(B, dtype=torch.float64, device=photo.device)
        free_frac = torch.empty(B, dtype=torch.float64, device=photo.device)
        for photos, _, grp in groups:
            s0, f0, _, _ = _scores_from_A(A0[None], data, photos, grp, R, mu, meth)
            free[photos], free_frac[photos] = s0[0].sum(-1), f0[0]
        cache[zkey] = free, free_frac
    free, free_frac = cache[zkey]
    return ScoreResult(score.sum(-1), score, frac, shadow, free, free_frac, coef, drift)


def gain_image(coefficients: torch.Tensor, degree: int, model_wall, resolution) -> torch.Tensor:
    """The wall gain ``1 + sum_k a_k x^i z^j`` (..., H, W) at ``resolution`` from coefficients
    (..., nq) fitted on a model wall of ``model_wall`` (rows, cols) pixels (:class:`ScoreResult`'s
    ``gain``): the monomials are evaluated at the same physical positions, whatever the
    resolution."""
    (Hm, Wm), (H, W) = model_wall, resolution
    dt, dev = coefficients.dtype, coefficients.device

    def coord(n_model, n):  # pixel centres of the n-grid in the model grid's [-1, 1] coordinates
        c = (torch.arange(n, dtype=dt, device=dev) + 0.5) * (n_model / n) - 0.5
        return 2 * c / max(n_model - 1, 1) - 1

    z = coord(Hm, H)[:, None].expand(H, W)  # polynomial_basis's row coordinate
    x = coord(Wm, W)[None, :].expand(H, W)
    q = torch.stack(monomials(x, z, degree))
    if coefficients.ndim < 1 or coefficients.shape[-1] != q.shape[0]:
        raise PeriscopeError(
            f"coefficients: expected shape (..., {q.shape[0]}) for degree {degree}, got "
            f"{tuple(coefficients.shape)}"
        )
    return 1 + torch.einsum("...k,khw->...hw", coefficients, q)


# ----------------------------------------------------------------------------------------- search
@dataclass(frozen=True)
class SearchStage:
    """One grid of the coarse-to-fine search.

    ``grid``: points per axis (x, y, z). ``scene``/``wall``: model resolutions. ``width``: soft
    visibility width in model wall pixels (None or 0: hard, pixel-centre shadows). ``shrink``:
    this stage's box spans ``+- shrink`` times the previous stage's grid spacing around the
    previous estimate (ignored for the first stage, which spans the search box). ``blur``: sd
    (model wall pixels) of a Gaussian blur of the photo and the model alike (0: none; see
    :func:`localize`). ``moves``: how many times a later stage whose best point lies on its own
    grid's face (not the search box's) is scored again on the same grid re-centred there, so that
    it follows the score beyond the previous stage's neighbourhood (a pattern search; ignored for
    the first stage).
    """

    grid: tuple[int, int, int] = (7, 7, 7)
    scene: tuple[int, int] = (10, 10)
    wall: tuple[int, int] = (32, 32)
    quadrature: int = 2
    width: float | None = 1.0
    shrink: float = 1.0
    blur: float = 0.0
    moves: int = 2

    def __post_init__(self):
        grid = tuple(self.grid)
        if len(grid) != 3 or any(isinstance(k, bool) or not isinstance(k, int) or k < 1 for k in grid):
            raise PeriscopeError(f"grid: expected 3 integers >= 1 (points along x, y, z), got {self.grid!r}")
        check_int(self.quadrature, "quadrature")
        if self.width is not None:
            check_positive(self.width, "width", strict=False)
        check_positive(self.shrink, "shrink")
        check_positive(self.blur, "blur", strict=False)
        check_int(self.moves, "moves", minimum=0)


SEARCH_WIDTHS = (3.0, 1.5, 0.75)  # the default search's soft widths (model wall pixels), annealed


def default_stages(
    grid=(7, 7, 7),
    widths=SEARCH_WIDTHS,
    scene_resolution=(16, 16),
    wall_resolution=(32, 32),
    quadrature: int = 2,
    blur=None,
    moves: int = 2,
) -> tuple[SearchStage, ...]:
    """The default search, annealed: one stage per soft width (model wall pixels), on the cheap
    ``scene_resolution`` x ``wall_resolution`` model (a (rows, cols) pair, or one pair per width:
    finer walls for the sharper stages). The first spans the box with ``grid``; its
    large blur widens the true pose's basin beyond the grid spacing (measured on the Table 1 photo:
    with width 0.5 the grid point 8 mm from the truth scores below one 37 mm away, with width 3 it
    wins). It blurs the model but not the photo, so too wide a width prefers poses nearer the scene,
    whose larger shadows make up the blurred one's contrast: on that photo's 7^3 grid the best
    point is 17 mm from the truth (the nearest grid point) at widths 2 and 3, the box's corner
    (100 mm) at 4. Each later stage is a 5 x 5 x 5 grid of half the spacing around the previous best,
    sharper, re-centred up to ``moves`` times on a best point at its face; the last one's maximum
    is interpolated. ``blur``: None, or one photo-and-model blur sd per width
    (:class:`SearchStage`)."""
    if not widths:
        raise PeriscopeError("widths: expected at least one soft width")
    n = len(widths)
    scenes = _per_width(scene_resolution, n, "scene_resolution")
    walls = _per_width(wall_resolution, n, "wall_resolution")
    blurs = [0.0] * n if blur is None else [check_positive(b, "blur", strict=False) for b in blur]
    if len(blurs) != n:
        raise PeriscopeError(f"blur: expected one sd per width ({n}), got {len(blurs)}")
    return tuple(
        SearchStage(tuple(grid) if k == 0 else (5, 5, 5), sc, wl, quadrature, wd, 1.0, bl, moves)
        for k, (wd, sc, wl, bl) in enumerate(zip(widths, scenes, walls, blurs, strict=True))
    )


def _search_box(search) -> tuple[tuple[float, float], ...]:
    if isinstance(search, Mapping):
        try:
            box = [search[k] for k in ("x", "y", "z")]
        except KeyError as e:
            raise PeriscopeError(f"search: expected keys x, y, z, missing {e}") from None
    elif all(hasattr(search, k) for k in ("x", "y", "z")):
        box = [search.x, search.y, search.z]
    else:
        raise PeriscopeError(f"search: expected {{x: [lo, hi], y: [...], z: [...]}}, got {search!r}")
    return tuple(check_range(b, f"search.{k}") for b, k in zip(box, "xyz", strict=True))


def _grid(box, n) -> tuple[torch.Tensor, list[torch.Tensor]]:
    axes = [
        torch.linspace(lo, hi, k, dtype=torch.float64)
        if k > 1
        else torch.tensor([(lo + hi) / 2], dtype=torch.float64)
        for (lo, hi), k in zip(box, n, strict=True)
    ]
    X, Y, Z = torch.meshgrid(*axes, indexing="ij")
    return torch.stack([X.flatten(), Y.flatten(), Z.flatten()], -1), axes


def _quadratic_peak(P: torch.Tensor, s: torch.Tensor, lo: torch.Tensor, hi: torch.Tensor, step: torch.Tensor):
    """Sub-grid maximum of scores ``s`` (n,) on a grid of points ``P`` (n, 3) with spacing ``step``
    (3,): a quadratic fitted (least squares) to the best point's neighbours within one step per
    axis (27 inside the grid; a score sharper than the grid is not quadratic over all of it), its
    maximum clamped to within one step of the best point and to the box [lo, hi]. An axis on which
    the best point has no neighbour on one side (it lies on the grid's face) keeps the best point's
    coordinate and the other axes are fitted on that plane; the best point itself where the fit is
    not concave. Candidates without a score (-inf: no shadow in the field of view) are left out."""
    best = P[int(s.argmax())]
    off = (P - best) / step  # grid steps from the best point
    near = torch.isfinite(s) & (off.abs() <= 1 + 1e-6).all(-1)
    lo, hi = torch.maximum(lo, best - step), torch.minimum(hi, best + step)
    active = [a for a in range(3) if len(torch.unique(off[near, a].round())) == 3]
    on = near & (off[:, [a for a in range(3) if a not in active]].abs() <= 1e-6).all(-1)
    k, X = len(active), off[on][:, active]
    pairs = [(a, b) for a in range(k) for b in range(a, k)]
    if not active or X.shape[0] < 1 + k + len(pairs):
        return best
    Phi = torch.stack([torch.ones_like(X[:, 0]), *X.unbind(-1), *(X[:, a] * X[:, b] for a, b in pairs)], 1)
    coef = torch.linalg.lstsq(Phi, (s[on] - s.max())[:, None]).solution[:, 0]
    g, Hm = coef[1 : 1 + k], torch.zeros(k, k, dtype=coef.dtype, device=coef.device)
    for c, (a, b) in zip(coef[1 + k :], pairs, strict=True):
        Hm[a, b] += c
        Hm[b, a] += c  # the diagonal twice: d^2/dx^2 of c x^2 is 2 c
    if not bool((torch.linalg.eigvalsh(Hm) < 0).all()):
        return best
    peak = best.clone()
    peak[active] = best[active] + step[active] * torch.linalg.solve(Hm, -g)
    return torch.minimum(torch.maximum(peak, lo), hi)


def _rows(x, idx, B: int):
    """``x[idx]`` of a tensor batched over the ``B`` photos; None and shared (1, ...) ones as they are."""
    return x[idx] if isinstance(x, torch.Tensor) and x.ndim and x.shape[0] == B else x


def _repeat_rows(x, k: int, B: int):
    """A tensor batched over ``B`` photos with each row repeated ``k`` times; None and shared
    (1, ...) ones as they are."""
    return x.repeat_interleave(k, 0) if isinstance(x, torch.Tensor) and x.ndim and x.shape[0] == B else x


def _local_maxima(volume: torch.Tensor, k: int) -> torch.Tensor:
    """(B, k) flat indices into ``volume`` (B, nx, ny, nz) of each row's ``k`` best local maxima (a
    finite point at least as high as its 26 neighbours), by score; where fewer, the best others."""
    v = volume.unsqueeze(1)
    peak = v >= torch.nn.functional.max_pool3d(v, 3, stride=1, padding=1)  # pads with -inf
    flat = volume.flatten(1)
    maxima = peak.flatten(1) & (flat > -math.inf)
    k = min(k, flat.shape[1])
    low = torch.full_like(flat, -math.inf)
    top = torch.where(maxima, flat, low).topk(k, 1).indices
    rest = torch.where(maxima, low, flat).topk(k, 1).indices
    n = maxima.sum(1, keepdim=True).clamp_max(k)  # how many of the k are true maxima
    j = torch.arange(k, device=flat.device)[None]
    return torch.where(j < n, top, rest.gather(1, (j - n).clamp_min(0)))


def _first_equal(points: torch.Tensor, group: int) -> torch.Tensor:
    """(B,) for each row of ``points`` (B, 3), the first row of its block of ``group`` consecutive
    rows (one photo's candidates) holding the same point; the row itself where none does."""
    B = points.shape[0]
    block = torch.arange(B, device=points.device) // group
    same = (points[:, None] == points[None]).all(-1) & (block[:, None] == block[None])
    return same.int().argmax(1)  # the first True: the diagonal is True


def _on_inner_face(i: torch.Tensor, n, blo, bhi, lo, hi) -> torch.Tensor:
    """(B,) whether flat grid index ``i`` (B,) of an ``n`` = (nx, ny, nz) grid over the boxes
    [``blo``, ``bhi``] (B, 3) lies on a face of its grid that is not a face of the search box
    [``lo``, ``hi``] (3,)."""
    idx = torch.stack([i // (n[1] * n[2]), (i // n[2]) % n[1], i % n[2]], -1)
    last = torch.tensor(n, device=i.device) - 1
    tol = 1e-9 * (hi - lo)
    inner = ((idx == 0) & (blo > lo + tol)) | ((idx == last) & (bhi < hi - tol))
    return (inner & (last > 0)).any(-1)


@dataclass
class LocalizationResult:
    """What :func:`localize` found, per photo.

    Attributes:
        position: (B, 3) estimated reference-point positions (m).
        score: (B,) score at the estimate's grid point of the last stage.
        contrast: (B,) how much better the best first-grid candidate explains the photo than no
            occluder: the log Bayes factor (``method="evidence"``; below 10 the photo carries no
            usable shadow information), the log likelihood ratio (``"profile"``, the same rule) or
            the captured-fraction ratio (``"projection"``; about 1: none).
        score_map: (B, nx, ny) first-stage scores, maximized over z (for plotting, x by y).
        score_volume: (B, nx, ny, nz) first-stage scores.
        score_axes: the first stage's (xs, ys, zs) axes.
        stages: per stage: ``box`` (B, 3, 2, its last grid's), ``best`` (B, 3), ``candidates``
            (the most that one photo scored), ``moves`` (B,) (times re-centred), ``seconds``.
        timings: seconds per stage name.
        reliable: (B,) False where the contrast is below the warning threshold.
        drift: (B, C) with a drift ``frame``: its estimate at the last stage's best grid point.
        candidates: (B, beam, 3) with ``beam`` > 1: every candidate's last-stage estimate (the
            first grid's best local maxima followed), and ``candidate_scores`` (B, beam) their
            last-stage scores; the best is ``position``.
    """

    position: torch.Tensor
    score: torch.Tensor
    contrast: torch.Tensor
    score_map: torch.Tensor
    score_volume: torch.Tensor
    score_axes: list[torch.Tensor]
    stages: list[dict] = field(default_factory=list)
    timings: dict = field(default_factory=dict)
    reliable: torch.Tensor | None = None
    drift: torch.Tensor | None = None
    candidates: torch.Tensor | None = None
    candidate_scores: torch.Tensor | None = None

    @property
    def history(self) -> list[dict]:
        return self.stages


def _contrast(res: ScoreResult, method: str) -> torch.Tensor:
    """(B,) how much better the best first-grid candidate explains the photo than no occluder at
    all: a log Bayes factor (evidence), a log likelihood ratio (profile) or a captured-fraction
    ratio (projection)."""
    ok = res.shadow[None] > 1e-12 if res.shadow.ndim == 1 else res.shadow > 1e-12
    ratio = method == "projection"
    v = res.fraction if ratio else res.score
    top = torch.where(ok, v, torch.full_like(v, -math.inf)).amax(1)
    c = top / res.free_fraction.clamp_min(1e-300) if ratio else top - res.free
    return torch.where(torch.isfinite(c), c, torch.zeros_like(c))


def _check_occluder(occluder):
    if not isinstance(occluder, Occluder):
        raise PeriscopeError(f"occluder: expected an Occluder, got {type(occluder).__name__}")


def localize(
    photo: torch.Tensor,
    geometry: Geometry,
    occluder: Occluder,
    search,
    *,
    valid: torch.Tensor | None = None,
    stages: Sequence[SearchStage] | None = None,
    grid=(7, 7, 7),
    widths=SEARCH_WIDTHS,
    scene_resolution=(16, 16),
    wall_resolution=(32, 32),
    quadrature: int = 2,
    blur=None,
    moves: int = 2,
    method: str = "evidence",
    differencing: bool = False,
    background: int | None = 0,
    nuisance: torch.Tensor | None = None,
    frame: torch.Tensor | None = None,
    frame_noise: float = 1.0,
    gain: int | None = None,
    alpha: float = 0.1,
    rank: int = 10,
    threshold: float | None = None,
    emitter=(0.0, 0.0),
    rotation: torch.Tensor | None = None,
    interpolate: bool = True,
    beam: int = 1,
    verbose: bool = False,
) -> LocalizationResult:
    """Localize the occluder's reference point in ``search`` from photos (B, C, H0, W0).

    Coarse-to-fine (see :class:`SearchStage`; default :func:`default_stages` from ``grid``,
    ``widths``, ``scene_resolution``, ``wall_resolution``, ``quadrature``, ``blur``, ``moves``):
    the first grid spans the box and is shared by all photos; later grids follow each photo's
    estimate (clamped to the box). ``rotation`` (3,) fixes an axis-angle orientation of the
    occluder (translation search only). Scoring options as :func:`localization_score`.
    ``verbose``: a progress line per stage on stderr.

    ``beam``: how many of the first grid's best local maxima (per photo) the later stages follow,
    each its own search; the best score at the last stage wins (``candidates`` of the result). One
    grid point of the coarse first stage can outscore the true pose's basin, whose later, sharper
    stages score it far higher (a lit room: experiments/ambient_localization.py); the later
    stages then cost ``beam`` times as much.

    ``blur`` (one sd per width, model wall pixels, or None) blurs the binned photo and every
    candidate's model with the same Gaussian. A soft ``width`` alone blurs the model's shadows but
    not the photo, so a wide one can move the score's peak (with a directional emitter or a smooth
    scene, by centimetres: experiments/d11_localization.py); blurring both compares like with like
    and widens the true pose's basin without moving it (pair it with a sharp ``width``). Blurred
    stages score their pixels as if independent, so the contrast is then computed without the
    blur, on the first grid's best candidate.

    Raises:
        PeriscopeError: bad input, or a search box from which no pose casts a shadow into the
        field of view.

    Warns:
        UserWarning: when a photo's score contrast is below 1.02 (no shadow information).
    """
    _check_occluder(occluder)
    B = _check_photo(photo)["B"]
    photo = photo.to(torch.float64)
    box = torch.tensor(_search_box(search), dtype=torch.float64, device=photo.device)  # (3, 2)
    D = geometry.depth
    if not (0 < float(box[1, 0]) and float(box[1, 1]) < D):
        raise PeriscopeError(
            f"search.y: expected a range strictly between the scene plane (0) and the wall "
            f"({D:g}), got [{float(box[1, 0]):g}, {float(box[1, 1]):g}]"
        )
    stages = (
        tuple(stages)
        if stages is not None
        else default_stages(grid, widths, scene_resolution, wall_resolution, quadrature, blur, moves)
    )
    if not stages:
        raise PeriscopeError("stages: expected at least one SearchStage")
    beam = check_int(beam, "beam", 1)
    rot = None
    if rotation is not None:
        rot = torch.as_tensor(rotation, dtype=torch.float64, device=photo.device).reshape(1, 3)

    def posed(p):  # (..., 3) -> (..., 3 | 6)
        return p if rot is None else torch.cat([p, rot.expand(*p.shape[:-1], 3)], -1)

    # scoring options shared by every stage (the model resolution and soft width vary per stage)
    kw = dict(
        valid=valid,
        method=method,
        differencing=differencing,
        background=background,
        nuisance=nuisance,
        frame=frame,
        frame_noise=frame_noise,
        gain=gain,
        alpha=alpha,
        emitter=emitter,
        rank=rank,
        threshold=threshold,
        visibility="soft",
    )
    result_stages, timings = [], {}
    est, spacing = None, None
    lo, hi = box[:, 0], box[:, 1]
    for k, st in enumerate(stages):
        t0 = time.perf_counter()
        bar = tqdm(
            desc=f"localize stage{k}",
            disable=not verbose,
            leave=False,
            file=sys.stderr,
            unit="pose",
            mininterval=0,
        )

        def tick(done, total, bar=bar) -> None:
            bar.total = total
            bar.update(done - bar.n)

        kw["progress"] = tick
        g = geometry.with_resolution(scene=st.scene, wall=st.wall)
        vis = dict(visibility="soft", width=st.width) if st.width else dict(visibility="hard", width=1.0)
        moved = torch.zeros(B, dtype=torch.long, device=photo.device)  # re-centrings per photo
        if k == 0:
            P, axes = _grid(box.tolist(), st.grid)
            boxes = box[None].expand(B, 3, 2)
            res = localization_score(
                photo, g, occluder, posed(P), quadrature=st.quadrature, blur=st.blur, **{**kw, **vis}
            )
            if bool((res.shadow <= 1e-12).all()):
                raise PeriscopeError(
                    "search: no pose in the search box x [{:g}, {:g}], y [{:g}, {:g}], z [{:g}, {:g}] "
                    "casts a "
                    "shadow into the camera's field of view on the wall (x [{:g}, {:g}], z [{:g}, {:g}]); "
                    "move or enlarge the box".format(
                        *box.flatten().tolist(), *geometry.wall.x, *geometry.wall.z
                    )
                )
            s = torch.where(res.shadow[None] > 1e-12, res.score, torch.full_like(res.score, -math.inf))
            i = s.argmax(1)
            est = P[i]
            if beam > 1 and len(stages) > 1:  # the later stages follow each photo's best local maxima
                est = P[_local_maxima(s.reshape(B, *st.grid), beam)].reshape(B * beam, 3)
            if st.blur:  # scored as if its blurred pixels were independent: the contrast without the blur
                res0 = localization_score(
                    photo,
                    g,
                    occluder,
                    posed(est)[:, None],
                    quadrature=st.quadrature,
                    **{**kw, **vis, "progress": None},
                )
                contrast = _contrast(res0, method)
            else:
                contrast = _contrast(res, method)
            n = st.grid
            vol = s.reshape(B, *n)
            first = dict(volume=vol, axes=axes)
            best_score = s.gather(1, i[:, None])[:, 0]
            drift = None if res.drift is None else res.drift[torch.arange(B), i]
            spacing = torch.tensor(
                [float(a[1] - a[0]) if len(a) > 1 else float(hi[j] - lo[j]) for j, a in enumerate(axes)],
                dtype=torch.float64,
            )
            Pb = P[None].expand(B, -1, -1)
            if beam > 1 and len(stages) > 1:  # from here on, one row per photo and candidate
                photo, B = photo.repeat_interleave(beam, 0), B * beam
                for key in ("valid", "nuisance", "frame"):
                    kw[key] = _repeat_rows(kw[key], beam, B // beam)
        else:
            n, half, centre = st.grid, st.shrink * spacing, est
            # a photo's candidates that reached one point go on as one: scored once, copied
            src = _first_equal(est, beam if beam > 1 else 1)
            own = src == torch.arange(B, device=src.device)
            todo, s, drifts = torch.nonzero(own).flatten(), None, None  # the rows to (re)score
            while True:
                blo = torch.maximum(centre - half, lo)
                bhi = torch.minimum(centre + half, hi)
                Pb = torch.stack([_grid(torch.stack([blo[j], bhi[j]], -1).tolist(), n)[0] for j in range(B)])
                boxes = torch.stack([blo, bhi], -1)
                sub = {key: _rows(kw[key], todo, B) for key in ("valid", "nuisance", "frame")}
                res = localization_score(
                    photo[todo],
                    g,
                    occluder,
                    posed(Pb[todo]),
                    quadrature=st.quadrature,
                    blur=st.blur,
                    **{**kw, **vis, **sub},
                )
                new = torch.where(res.shadow > 1e-12, res.score, torch.full_like(res.score, -math.inf))
                if s is None:
                    s = new.new_full((B, new.shape[1]), -math.inf)
                    drifts = None if res.drift is None else res.drift.new_zeros((B, *res.drift.shape[1:]))
                s[todo] = new
                if drifts is not None:
                    drifts[todo] = res.drift
                s, drifts = s[src], None if drifts is None else drifts[src]
                i = s.argmax(1)
                est = Pb[torch.arange(B), i]
                # (B,) photos whose best point lies on a face to move past, with moves left
                face = _on_inner_face(i, n, blo, bhi, lo, hi) & (moved < st.moves)
                if not bool(face.any()):
                    break
                moved = moved + face
                todo = torch.nonzero(face & own).flatten()
                centre = torch.where(face[:, None], est, centre)
                bar.reset()
            best_score = s.gather(1, i[:, None])[:, 0]
            drift = None if drifts is None else drifts[torch.arange(B), i]
            spacing = torch.stack([(bhi - blo)[:, j] / max(n[j] - 1, 1) for j in range(3)], -1).amax(0)
        if interpolate and k == len(stages) - 1 and k > 0:
            cells = (torch.tensor(st.grid, dtype=boxes.dtype) - 1).clamp_min(1)
            steps = (boxes[..., 1] - boxes[..., 0]) / cells  # (B, 3) the last grid's spacing
            est = torch.stack(
                [_quadratic_peak(Pb[j], s[j], boxes[j, :, 0], boxes[j, :, 1], steps[j]) for j in range(B)]
            )
        bar.close()
        dt = time.perf_counter() - t0
        name = f"stage{k}"
        timings[name] = dt
        result_stages.append(
            dict(
                box=boxes.clone(),
                best=est.clone(),
                candidates=int(Pb.shape[1]) * (1 + int(moved.max())),
                moves=moved.clone(),
                seconds=dt,
                scene=st.scene,
                wall=st.wall,
                width=st.width,
                blur=st.blur,
            )
        )
        if verbose:
            print(
                f"localize {name}: {result_stages[-1]['candidates']} candidates"
                f"{f' (re-centred {moved.tolist()} times)' if bool(moved.any()) else ''}, "
                f"scene {st.scene}, wall {st.wall}: "
                f"{' '.join(_fmt(e) for e in est.tolist())} m ({dt:.2f} s)",
                file=sys.stderr,
                flush=True,
            )
    candidates = candidate_scores = None
    if beam > 1 and len(stages) > 1:  # each photo's best-scoring candidate at the last stage
        B //= beam
        candidates, candidate_scores = est.reshape(B, beam, -1), best_score.reshape(B, beam)
        win = torch.arange(B, device=est.device) * beam + candidate_scores.argmax(1)
        est, best_score = est[win], best_score[win]
        drift = None if drift is None else drift[win]
        stage0 = result_stages[0]
        stage0["best"] = stage0["best"].reshape(B, beam, -1)[:, 0]  # the first grid's best point
        for r in result_stages[1:]:
            r.update(box=r["box"][win], best=r["best"][win], moves=r["moves"][win])
    low = _LOW_CONTRAST[method]
    reliable = contrast >= low
    what = {
        "evidence": "log Bayes factor over no occluder",
        "profile": "log likelihood ratio over no occluder",
        "projection": "captured-fraction ratio over no occluder",
    }[method]
    for j in torch.nonzero(~reliable).flatten().tolist():
        warnings.warn(
            f"localize: photo {j} shows no clear occluder shadow (score contrast, {what} = "
            f"{float(contrast[j]):.4g} < {low:g}); the position estimate is unreliable",
            stacklevel=2,
        )
    vol = first["volume"]
    return LocalizationResult(
        position=est,
        score=best_score,
        contrast=contrast,
        score_map=vol.amax(-1),
        score_volume=vol,
        score_axes=first["axes"],
        stages=result_stages,
        timings=timings,
        reliable=reliable,
        drift=drift,
        candidates=candidates,
        candidate_scores=candidate_scores,
    )


# ------------------------------------------------------------------------------------- refinement
def refinement_objective(
    pose: torch.Tensor,
    photo: torch.Tensor,
    geometry: Geometry,
    occluder: Occluder,
    **kwargs,
) -> torch.Tensor:
    """The refinement objective ``-score`` (B,) of :func:`localization_score` at poses (B, 3|6),
    one pose per photo, differentiable in ``pose`` (soft visibility). Keyword arguments as
    :func:`localization_score` (``visibility`` is forced to ``"soft"``)."""
    kwargs = {**kwargs, "visibility": "soft"}
    return -localization_score(photo, geometry, occluder, pose[:, None], **kwargs).score[:, 0]


def emitter_scores(
    photo: torch.Tensor,
    geometry: Geometry,
    occluder: Occluder,
    pose: torch.Tensor,
    emitters,
    **kwargs,
) -> torch.Tensor:
    """Scores (B, K) of each photo (B, C, H, W) at its pose (B, 3 | 6) under each of ``emitters``
    (K pairs ``[horizontal, vertical]`` of cos exponents, as ``Transport``'s ``emitter``), with
    :func:`localization_score`'s other options ``kwargs`` (no ``emitter``). The scene's angular
    emission shapes the falloff across the wall, so the photo tells profiles apart by thousands
    of log units where the pose is within centimetres (a simulated D11 photo, cos^1 x cos^12:
    12 beats 18 by 24000 at the truth, by 1100 at the estimate a cos^18 model gave, 157 mm off)."""
    if "emitter" in kwargs:
        raise PeriscopeError("emitter_scores: give the profiles as emitters, not emitter")
    check_shape(photo, ["B", "C", "H", "W"], "photo")
    pose = torch.as_tensor(pose, dtype=torch.float64, device=photo.device)
    check_shape(pose, [photo.shape[0], "P"], "pose")
    bad = PeriscopeError(
        f"emitters: expected one or more [horizontal, vertical] exponents >= 0, got {emitters!r}"
    )
    try:
        pairs = [tuple(float(v) for v in e) for e in emitters]
    except (TypeError, ValueError):
        raise bad from None
    if not pairs or any(len(e) != 2 or min(e) < 0 or not all(map(math.isfinite, e)) for e in pairs):
        raise bad
    cols = [
        localization_score(photo, geometry, occluder, pose[:, None], emitter=e, **kwargs).score[:, 0]
        for e in pairs
    ]
    return torch.stack(cols, 1)


def shift_neighbours(
    photo: torch.Tensor,
    geometry: Geometry,
    occluder: Occluder,
    pose: torch.Tensor,
    lattice: tuple[int, int] | None = None,
    **kwargs,
) -> tuple[torch.Tensor, torch.Tensor]:
    """How much worse the poses score that cast the shadows of the scene shifted by one patch.

    Translating the occluder parallel to the wall by ``d`` casts the shadows of the scene shifted
    by ``d D / (D - y)``; with a free scene on ``geometry``'s grid, the translations by one patch
    (``patch (D - y) / D`` along x and z, ``y`` the pose's depth) are the same model but for the
    scene rectangle's edges (a strip of patches gained at one side, lost at the other) and the
    radiometric falloff. Their score deficit is what the photo holds against those neighbours:
    small where the scene is dark at its rectangle's edges and a free background has taken the
    falloff, large where the scene is lit up to its edges (experiments/ambient_localization.py).
    Each lattice point, the pose's own included, is scored as the best of a 3 x 3 grid a quarter
    of a lattice step apart in x and z around it (a local maximum need not sit exactly one step
    away, nor exactly at the pose).

    Args:
        photo, geometry, occluder: as :func:`localization_score` (``geometry`` the model's grid).
        pose: (B, 3|6) one pose per photo (its rotation kept).
        lattice: (rows, cols) of the scene grid whose one-patch shifts make the lattice (None:
            ``geometry``'s own): a finer model's verdict on a coarser model's lattice points.
        **kwargs: scoring options of :func:`localization_score` (``visibility`` forced soft).

    Returns:
        ``offsets`` (B, 8, 3) m, the best point of each neighbour's neighbourhood from that of the
        pose (the 3 x 3 lattice in x and z, its centre left out), and ``deficit`` (B, 8), the best
        score around the pose minus that around each neighbour (log units; negative: the
        neighbour scores higher).
    """
    pose = check_pose(pose).to(torch.float64)
    B, P = pose.shape
    s = geometry.scene
    rows, cols = s.resolution if lattice is None else _resolution(lattice, "lattice")
    step = torch.tensor(
        [(s.x[1] - s.x[0]) / cols, (s.z[1] - s.z[0]) / rows],
        dtype=torch.float64,
        device=pose.device,
    ) * ((geometry.depth - pose[:, 1:2]) / geometry.depth)  # (B, 2): one patch, mapped to the occluder
    u = torch.tensor([-1.0, 0.0, 1.0], dtype=torch.float64)
    ij = torch.cartesian_prod(u, u)  # (9, 2) the lattice, its centre (the pose) at index 4
    local = 0.25 * ij  # (9, 2) the neighbourhood of each, in lattice steps
    xz = (ij[:, None] + local[None]).to(pose.device)[None] * step[:, None, None]  # (B, 9, 9, 2)
    offsets = torch.zeros(B, 9, 9, P, dtype=torch.float64, device=pose.device)
    offsets[..., 0], offsets[..., 2] = xz[..., 0], xz[..., 1]
    poses = (pose[:, None, None] + offsets).reshape(B, -1, P)
    score = localization_score(photo, geometry, occluder, poses, **{**kwargs, "visibility": "soft"}).score
    best, k = score.reshape(B, 9, 9).max(-1)
    chosen = offsets.gather(2, k[..., None, None].expand(B, 9, 1, P))[:, :, 0, :3]
    keep = [0, 1, 2, 3, 5, 6, 7, 8]
    return chosen[:, keep] - chosen[:, 4:5], best[:, 4:5] - best[:, keep]


@dataclass
class RefinementResult:
    """What :func:`refine` did, per photo.

    Attributes:
        position: (B, 3) (or (B, 6)) refined poses: per photo, the end of the start that scores
            best on the last width's model.
        history: the chosen start's run per photo: ``loss`` (steps, B) objective per evaluation,
            ``position`` (steps, B, 3), ``grad_norm`` (steps, B), ``width`` (steps,). Photos are
            refined independently, so their runs differ in length: each width's block is as long
            as its longest run, and a photo's shorter run is padded with NaN.
        timings: seconds per phase (each width summed over photos and starts, ``select``, ``pose``).
        starts: (B, S, 3) the starts (the estimate first), ``ends`` (B, S, 3) where they ended,
            ``end_scores`` (B, S) their scores on the last width's model (higher is better) and
            ``chosen`` (B,) the index kept.
        ambiguity: (B,) metres from the kept end to the farthest end, or with ``hops`` lattice
            neighbour, scoring within ``_TIE`` = 3 log units of it (0: none; NaN with a single
            start and no hops, or ``"projection"``, whose scores are not log-likelihoods). Above
            2 mm, :func:`refine` warns: typically neighbouring points of the scene grid's pose
            lattice that the photo cannot tell apart.
        contrast: (B,) the kept end's score contrast on the last width's model over the same model
            without an occluder (as :class:`LocalizationResult`'s); below 10 (1.02 for
            ``"projection"``) :func:`refine` warns that the photo shows no usable shadow there.
        drift: (B, C) with a drift ``frame``: its estimate at the kept end (the photo's ambient
            light ``1 + drift`` times the frame's).
        hops: (B,) how many times the kept end moved to a better lattice neighbour (``hops`` of
            :func:`refine`; its ``ends`` entry is then the hop's end, and ``history`` goes on with
            the hops' runs of the last width).
        neighbour_offsets, neighbour_deficit: with ``hops``, :func:`shift_neighbours` at the kept
            end on the last width's model: (B, 8, 3) m and (B, 8) log units (negative: the
            neighbour scores higher); None without.
    """

    position: torch.Tensor
    history: dict
    timings: dict
    starts: torch.Tensor | None = None
    ends: torch.Tensor | None = None
    end_scores: torch.Tensor | None = None
    chosen: torch.Tensor | None = None
    ambiguity: torch.Tensor | None = None
    contrast: torch.Tensor | None = None
    drift: torch.Tensor | None = None
    hops: torch.Tensor | None = None
    neighbour_offsets: torch.Tensor | None = None
    neighbour_deficit: torch.Tensor | None = None


_TIE = 3.0  # log-likelihood units within which two refinement ends count as tied
_AMBIGUOUS = 2e-3  # metres between tied ends above which refine warns


def _per_width(res, n: int, name: str) -> list[tuple[int, int]]:
    """One (rows, cols) model resolution per soft width: a pair is shared, a sequence of pairs aligned."""
    res = (
        [tuple(int(v) for v in res)]
        if len(res) == 2 and all(isinstance(v, int) for v in res)
        else [tuple(int(v) for v in r) for r in res]
    )
    if len(res) == 1:
        res = res * n
    if len(res) != n or any(len(r) != 2 or min(r) < 1 for r in res):
        raise PeriscopeError(f"{name}: expected (rows, cols) or one per width ({n}), got {res!r}")
    return res


def _start_offsets(spread, dtype, device) -> torch.Tensor:
    """(S, 3) start offsets (m): zero, then +-s along x, y and z for each ``s`` in ``spread``."""
    spread = [spread] if isinstance(spread, (int, float)) else list(spread)
    rows = [torch.zeros(3, dtype=dtype, device=device)]
    eye = torch.eye(3, dtype=dtype, device=device)
    for s in spread:
        check_positive(s, "spread")
        rows += [sign * float(s) * eye[i] for i in range(3) for sign in (-1.0, 1.0)]
    return torch.stack(rows)


def _fmt(p) -> str:
    """A position (x, y, z) in metres for a progress line."""
    return "(" + ", ".join(f"{v:.4f}" for v in p) + ")"


def _lbfgs_schedule(photo, valid, occluder, start, rest, schedule, tol, radius, kw, timings, verbose=False):
    """One photo (1, C, H, W), one start (1, 3): L-BFGS per width of ``schedule`` ((width, model
    geometry, iterations), ...), each within ``radius`` mm of its own start (``verbose``: a line per
    width on stderr). Returns the end (1, 3) and the run's history (lists)."""
    scale = 1e-3  # optimize in millimetres: gradients and steps of order one
    hist = dict(loss=[], position=[], width=[], grad_norm=[])
    for wd, g, its in schedule:
        t0 = time.perf_counter()
        # theta = start + radius tanh(u / radius) (mm): a smooth trust region around this width's start
        u = torch.zeros_like(start, requires_grad=True)
        opt = torch.optim.LBFGS(
            [u],
            lr=1.0,
            max_iter=its,
            max_eval=2 * its + 2,
            tolerance_change=tol / scale,
            tolerance_grad=1e-9,
            history_size=10,
            line_search_fn="strong_wolfe",
        )

        def theta(u=u, start=start):
            return start + scale * radius * torch.tanh(u / radius)

        def closure(wd=wd, theta=theta, opt=opt, u=u, g=g):
            opt.zero_grad()
            th = theta()
            loss = refinement_objective(
                torch.cat([th, rest], -1), photo, g, occluder, valid=valid, width=wd, **kw
            ).sum()
            loss.backward()
            hist["loss"].append(float(loss.detach()))
            hist["position"].append(th.detach()[0].clone())
            hist["width"].append(float(wd))
            hist["grad_norm"].append(float(u.grad.norm()))
            return loss

        n0 = len(hist["loss"])
        opt.step(closure)
        start = theta().detach()
        dt = time.perf_counter() - t0
        timings[f"width {wd:g}"] = timings.get(f"width {wd:g}", 0.0) + dt
        if verbose:
            print(
                f"refine width {wd:g}, scene {g.scene.resolution}, wall {g.wall.resolution}: "
                f"{len(hist['loss']) - n0} evaluations, {_fmt(start[0].tolist())} m ({dt:.2f} s)",
                file=sys.stderr,
                flush=True,
            )
    return start, hist


def _stack_histories(runs: list[dict], widths) -> dict:
    """Per-photo run histories -> (steps, B) tensors, each width's block padded with NaN."""
    nan3 = torch.full((3,), float("nan"), dtype=torch.float64)
    cols: dict = dict(loss=[], position=[], grad_norm=[], width=[])
    for wd in widths:
        blocks = [[i for i, v in enumerate(r["width"]) if v == float(wd)] for r in runs]
        for k in range(max(len(ix) for ix in blocks)):
            at = [(r, ix[k]) if k < len(ix) else (None, None) for r, ix in zip(runs, blocks, strict=True)]
            cols["width"].append(float(wd))
            for key in ("loss", "grad_norm"):
                cols[key].append([float("nan") if r is None else r[key][i] for r, i in at])
            pos = [nan3 if r is None else r["position"][i].cpu() for r, i in at]
            cols["position"].append(torch.stack(pos))
    B, f64 = len(runs), torch.float64
    return dict(
        loss=torch.tensor(cols["loss"], dtype=f64).reshape(-1, B),
        position=torch.stack(cols["position"]),  # every run evaluates at least once
        width=torch.tensor(cols["width"], dtype=f64),
        grad_norm=torch.tensor(cols["grad_norm"], dtype=f64).reshape(-1, B),
    )


def refine(
    photo: torch.Tensor,
    geometry: Geometry,
    occluder: Occluder,
    pose: torch.Tensor,
    *,
    valid: torch.Tensor | None = None,
    model_scene=((24, 24), (32, 32)),
    model_wall=((42, 42), (63, 63)),
    widths: Sequence[float] = (0.5, 0.25),
    iterations: int | Sequence[int] = (8, 8),
    spread: float | Sequence[float] = (),
    tol: float = 1e-5,
    max_step: float = 0.01,
    quadrature: int = 2,
    method: str = "evidence",
    differencing: bool = False,
    background: int | None = 0,
    nuisance: torch.Tensor | None = None,
    frame: torch.Tensor | None = None,
    frame_noise: float = 1.0,
    gain: int | None = None,
    alpha: float = 0.1,
    emitter=(0.0, 0.0),
    hops: int = 0,
    verbose: bool = False,
) -> RefinementResult:
    """Refine occluder poses (B, 3|6) from their localization estimates.

    For each soft width in ``widths`` (model wall pixels, annealed towards the pixel-integrated
    hard shadow), ``torch.optim.LBFGS`` (strong Wolfe line search, the pose in millimetres) runs at
    most ``iterations`` iterations (one number, or one per width) on :func:`refinement_objective`
    at that width's model resolutions ``model_scene`` x ``model_wall`` (a (rows, cols) pair, or one
    per width: coarse models first, they are cheap), stopping when a step moves less than ``tol``
    metres; a step is bounded smoothly by ``max_step`` metres per width
    (``theta = start + r tanh(u / r)``).

    Every photo is refined on its own (its own optimizer and line search: a photo's result does not
    depend on the rest of the batch). ``spread`` (metres, one value or several) adds starts at
    ``+-s`` along x, y and z around the estimate; every start runs the whole schedule and the end
    that scores best on the last width's model is kept (a wider net where the search's estimate
    lies outside the refinement model's basin). The scene is marginalized in the objective;
    recover it at the refined pose with TV-FISTA (:func:`torchperiscope.solvers.tv_fista`, as the
    pipeline does; with a drift ``frame``, of ``photo - drift * frame``, ``RefinementResult.drift``).
    ``hops``: up to that many times, the kept end's lattice neighbours are scored
    (:func:`shift_neighbours`, on the last width's model) and, where one scores higher, the last
    width runs again from it and its end replaces the kept one if it scores higher still
    (``RefinementResult.hops``): a start on one point of the scene grid's pose lattice does not
    leave it by itself (a lit room, the scene dark at its edges: experiments/ambient_localization.py).
    The neighbours of the final end are scored too (``RefinementResult.neighbour_deficit``), and
    one within 3 log units of it counts in ``ambiguity`` as a tied end does.
    ``verbose``: progress lines on stderr, per width and start and per photo.
    """
    _check_occluder(occluder)
    B = _check_photo(photo)["B"]
    photo = photo.to(torch.float64)
    pose = check_pose(torch.as_tensor(pose, dtype=torch.float64)).to(photo.device)
    if pose.shape[0] != B:
        raise PeriscopeError(f"pose: expected one pose per photo, ({B}, 3|6), got {tuple(pose.shape)}")
    _check_valid(valid, photo, B)
    for extra, name in ((nuisance, "nuisance"), (frame, "frame")):  # sliced per photo below
        if isinstance(extra, torch.Tensor) and extra.ndim:
            check_batch(extra, B, name, " (the photo batch)")
    if not widths:
        raise PeriscopeError("widths: expected a non-empty sequence of soft widths")
    for wd in widths:
        check_positive(wd, "widths")
    n = len(widths)
    scenes, walls = _per_width(model_scene, n, "model_scene"), _per_width(model_wall, n, "model_wall")
    iters = [iterations] * n if isinstance(iterations, int) else list(iterations)
    if len(iters) != n or any(not isinstance(k, int) or k < 1 for k in iters):
        raise PeriscopeError(
            f"iterations: expected an integer >= 1 or one per width ({n}), got {iterations!r}"
        )
    hops = check_int(hops, "hops", 0)
    radius = check_positive(max_step, "max_step") / 1e-3
    tol = check_positive(tol, "tol", strict=False)
    offsets = _start_offsets(spread, torch.float64, photo.device)
    schedule = [
        (float(wd), geometry.with_resolution(scene=ms, wall=mw), its)
        for wd, ms, mw, its in zip(widths, scenes, walls, iters, strict=True)
    ]
    # scoring options shared by every width and photo
    kw = dict(
        method=method,
        differencing=differencing,
        background=background,
        frame_noise=frame_noise,
        gain=gain,
        alpha=alpha,
        emitter=emitter,
        quadrature=quadrature,
    )
    shared: dict = {}  # the photo-independent cache entries (transport setups, priors)
    timings: dict = {}
    t_all = time.perf_counter()
    starts = pose[:, None, :3] + offsets
    ends, end_scores, chosen, runs, ambiguity, contrast, drift, hopped = [], [], [], [], [], [], [], []
    neighbours = []  # with hops: (offsets (8, 3), deficit (8,)) at each photo's kept end
    for i in range(B):
        y_i = photo[i : i + 1]
        v_i = _rows(valid, slice(i, i + 1), B)
        kw["nuisance"], kw["frame"] = _rows(nuisance, slice(i, i + 1), B), _rows(frame, slice(i, i + 1), B)
        rest = pose[i : i + 1, 3:]
        kw["_cache"] = {k: v for k, v in shared.items() if k[0] not in _PHOTO_ENTRIES}
        got = [
            _lbfgs_schedule(y_i, v_i, occluder, s[None], rest, schedule, tol, radius, kw, timings, verbose)
            for s in starts[i]
        ]
        e = torch.cat([g[0] for g in got])
        t0 = time.perf_counter()  # the ends scored on the last model: which to keep, and its contrast
        wd, g_last, _ = schedule[-1]

        def last_scores(ends, y_i=y_i, v_i=v_i, rest=rest, g_last=g_last, wd=wd):
            with torch.no_grad():
                return localization_score(
                    y_i,
                    g_last,
                    occluder,
                    torch.cat([ends, rest.expand(len(ends), -1)], -1)[None],
                    valid=v_i,
                    visibility="soft",
                    width=wd,
                    **kw,
                )

        res = last_scores(e)
        timings["select"] = timings.get("select", 0.0) + time.perf_counter() - t0
        hop, near, extra = 0, None, {key: [] for key in got[0][1]}
        while hops:  # the kept end's lattice neighbours; a better one: the last width again from it
            t0 = time.perf_counter()
            k = int(res.score[0].argmax())
            here = torch.cat([e[k], rest[0]])[None]
            with torch.no_grad():
                off, deficit = shift_neighbours(y_i, g_last, occluder, here, valid=v_i, width=wd, **kw)
            near = (off[0], deficit[0])  # at the kept end, as it stands
            j = int(deficit[0].argmin())
            timings["hops"] = timings.get("hops", 0.0) + time.perf_counter() - t0
            if hop == hops or not float(deficit[0, j]) < 0:
                break
            start, last = (e[k] + off[0, j])[None], schedule[-1:]
            end, run = _lbfgs_schedule(
                y_i, v_i, occluder, start, rest, last, tol, radius, kw, timings, verbose
            )
            trial = torch.cat([e[:k], end, e[k + 1 :]])
            new = last_scores(trial)  # every end, the hop's in the kept one's place: scored once
            if not float(new.score[0, k]) > float(res.score[0, k]):
                break
            e, res, hop = trial, new, hop + 1
            for key, v in run.items():
                extra[key] += v
        hopped.append(hop)
        sc = res.score[0]
        contrast.append(_contrast(res, method)[0])
        shared.update(kw["_cache"])
        k = int(sc.argmax())
        if res.drift is not None:
            drift.append(res.drift[0, k])
        # the poses the kept one is compared with: every end, and with hops its lattice neighbours
        cand, cand_sc = e, sc
        if near is not None:
            neighbours.append(near)
            cand, cand_sc = torch.cat([e, e[k] + near[0]]), torch.cat([sc, sc[k] - near[1]])
        dist = (cand - e[k]).norm(dim=1)
        tied = cand_sc >= sc[k] - _TIE  # all False with NaN scores
        scored = len(cand) > 1 and method != "projection"  # log-likelihood units to compare
        amb = dist[tied].max() if scored else torch.full_like(dist[0], math.nan)
        ambiguity.append(amb)
        if float(amb) > _AMBIGUOUS:
            far = int(torch.where(tied, dist, -1.0).argmax())
            pos = " and ".join(f"({', '.join(f'{v:.4f}' for v in p.tolist())})" for p in (e[k], cand[far]))
            what = "ends" if far < len(e) else "end and its lattice neighbour"
            warnings.warn(
                f"refine: photo {i}: the {what} {pos} m, {1e3 * float(amb):.1f} mm apart, score within "
                f"{_TIE:g} log units of each other ({float(sc[k] - cand_sc[far]):.2f}): the photo does not "
                "tell these poses apart (typically neighbouring points of the scene grid's pose "
                "lattice); see RefinementResult.ambiguity",
                stacklevel=2,
            )
        low = _LOW_CONTRAST[method]
        if float(contrast[-1]) < low:
            warnings.warn(
                f"refine: photo {i}: the refined pose explains the photo hardly better than no occluder "
                f"(score contrast {float(contrast[-1]):.4g} < {low:g}): the photo shows no usable shadow "
                "there, and the pose is unreliable; see RefinementResult.contrast",
                stacklevel=2,
            )
        ends.append(e)
        end_scores.append(sc)
        chosen.append(k)
        runs.append({key: v + extra[key] for key, v in got[k][1].items()})  # and the hops' runs
        if verbose:
            print(
                f"refine photo {i}: {len(e)} start(s), kept {k} at {_fmt(e[k].tolist())} m "
                f"(score {float(sc[k]):.1f}; {sum(len(g[1]['loss']) for g in got)} evaluations)",
                file=sys.stderr,
                flush=True,
            )
    ends_t = torch.stack(ends)
    chosen_t = torch.tensor(chosen, dtype=torch.long, device=photo.device)
    position = torch.cat([ends_t[torch.arange(B, device=photo.device), chosen_t], pose[:, 3:]], -1)
    timings["pose"] = time.perf_counter() - t_all
    return RefinementResult(
        position,
        _stack_histories(runs, [s[0] for s in schedule]),
        timings,
        starts=starts,
        ends=ends_t,
        end_scores=torch.stack(end_scores),
        chosen=chosen_t,
        ambiguity=torch.stack(ambiguity),
        contrast=torch.stack(contrast),
        drift=torch.stack(drift) if drift else None,
        hops=torch.tensor(hopped, dtype=torch.long, device=photo.device),
        neighbour_offsets=torch.stack([n[0] for n in neighbours]) if neighbours else None,
        neighbour_deficit=torch.stack([n[1] for n in neighbours]) if neighbours else None,
    )


class OccluderLocalizer(torch.nn.Module):
    """A thin module around :func:`localize` and :func:`refine` with a fixed configuration.

    ``forward(photo, valid=None, frame=None)`` returns ``(LocalizationResult, RefinementResult |
    None)``; a drift ``frame`` (the ambient frame subtracted from ``photo``) is profiled out in the
    refinement, the search scoring the plain difference (as the pipeline does).
    """

    def __init__(
        self,
        geometry: Geometry,
        occluder: Occluder,
        search,
        *,
        refine: bool = True,
        localize_kwargs: dict | None = None,
        refine_kwargs: dict | None = None,
    ):
        super().__init__()
        _check_occluder(occluder)
        self.geometry, self.occluder, self.search = geometry, occluder, _search_box(search)
        self.do_refine = refine
        self.localize_kwargs = dict(localize_kwargs or {})
        self.refine_kwargs = dict(refine_kwargs or {})

    def forward(
        self, photo: torch.Tensor, valid: torch.Tensor | None = None, frame: torch.Tensor | None = None
    ):
        loc = localize(
            photo,
            self.geometry,
            self.occluder,
            dict(zip("xyz", self.search, strict=True)),
            valid=valid,
            **self.localize_kwargs,
        )
        ref = None
        if self.do_refine:
            kw = {**self.refine_kwargs, "frame": frame}
            ref = refine(photo, self.geometry, self.occluder, loc.position, valid=valid, **kw)
        return loc, ref

    def extra_repr(self) -> str:
        return (
            f"occluder={self.occluder.name}, search={self.search}, refine={self.do_refine}, "
            f"localize={self.localize_kwargs}, refine_kwargs={self.refine_kwargs}"
        )
