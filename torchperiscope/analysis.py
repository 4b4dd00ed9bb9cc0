"""Conditioning analysis: the computational field of view (CFOV) and the Cramér–Rao bound (paper Sec. 3).

* **CFOV** -- the points of the hidden plane y = 0 from which the occluder casts a shadow that is
  nonempty, falls at least partly in the camera FOV and does not cover all of it (paper Fig. 2).
  :func:`cfov_mask` measures it per scene patch with exact hard visibility on a wall grid;
  :func:`cfov_polygon` gives its boundary by projecting the FOV corners through the occluder's
  vertices; :func:`plot_cfov` draws that boundary over a scene image.
* **CRB** (eqs. 8-9) -- with white Gaussian noise of standard deviation ``sigma`` and a known
  occluder, the variance of any unbiased estimate of scene pixel n is at least
  ``sigma^2 [(A^T A)^{-1}]_nn``. :func:`crb` evaluates it stably from the SVD of A and says which
  pixels float64 cannot resolve at all; :func:`crb_map` builds A with and without the occluder for
  a geometry and returns both maps with the CFOV.
* **Pose CRB** -- :func:`pose_crb`: the bound on the occluder pose from one photo of a known
  scene, with the scene's brightness, its in-plane placement and a smooth ambient background as
  unknown nuisances. Translating an occluder parallel to the wall casts nearly the shadows of the
  scene shifted by ``D / (D - y)`` times as much, so what is left once the scene's placement is
  unknown is the radiometric falloff and the scene's edges -- and a free background takes most of
  the falloff (experiments/ambient_crb.py). :func:`noise_sigma` estimates the photo's noise level
  for it, and :func:`rebinned_sigma` carries that level to another wall resolution;
  :func:`fit_chi2` says whether the model explains the photo down to that noise at all (the bound
  assumes it does).

Scene images follow :mod:`torchperiscope.geometry`: (B, h, w), row 0 = largest z, column 0 =
largest x (the hidden plane as seen from the wall); units are metres.
"""

from __future__ import annotations

import math
import sys
from dataclasses import dataclass, replace

import numpy as np
import torch

from ._checks import (
    PeriscopeError,
    as_batch,
    check_batch,
    check_finite,
    check_int,
    check_positive,
    check_shape,
)
from .geometry import Geometry, ScenePlane, grid_quadrature
from .occluders import Occluder, check_pose
from .operators import polynomial_basis
from .visibility import check_between, edge_lines, project

__all__ = [
    "cfov_mask",
    "cfov_polygon",
    "plot_cfov",
    "scene_extent",
    "crb",
    "CRBResult",
    "crb_map",
    "CRBMap",
    "pose_crb",
    "PoseCRB",
    "noise_sigma",
    "rebinned_sigma",
    "fit_chi2",
    "gain_test",
    "GainTest",
    "resolved_range",
]

_CHUNK_ELEMENTS = 1 << 21  # (B, sources, F, K, W) elements per chunk in cfov_mask


# ----------------------------------------------------------------------------------------------
# Computational field of view
# ----------------------------------------------------------------------------------------------


def _posed_vertices(geometry: Geometry, occluder: Occluder, pose) -> torch.Tensor:
    if not isinstance(geometry, Geometry):
        raise PeriscopeError(f"geometry: expected a Geometry, got {type(geometry).__name__}")
    if not isinstance(occluder, Occluder):
        raise PeriscopeError(f"occluder: expected an Occluder, got {type(occluder).__name__}")
    pose = check_pose(pose).to(torch.float64)
    V = occluder.vertices(pose).detach()
    check_between(V, geometry.depth)
    return V


def cfov_mask(
    geometry: Geometry,
    occluder: Occluder,
    pose: torch.Tensor,
    *,
    samples: int = 4,
    wall_resolution: tuple[int, int] | None = None,
) -> torch.Tensor:
    """Fraction of each scene patch inside the computational field of view.

    A point source on y = 0 is in the CFOV when the occluder's hard shadow covers at least one and
    not all of the wall samples of the camera FOV. Each patch is sampled at ``samples x samples``
    sub-cell centres (as :func:`~torchperiscope.geometry.grid_quadrature`), so the result is a
    multiple of ``1 / samples^2``.

    Args:
        geometry: scene plane (sets h, w) and wall (the FOV).
        occluder: the occluder; pose: (B, 3) or (B, 6) poses, metres (radians).
        samples: sources per patch and axis.
        wall_resolution: (H, W) of the wall grid the shadow is tested on; defaults to the
            geometry's wall resolution, i.e. the samples the transport matrix uses, so that a patch
            is "in" exactly when its sources' columns differ from the unoccluded ones. A coarser
            grid is cheaper but may miss thin parts (a bar's shadow narrower than a pixel).
    Returns:
        (B, h, w) float64 in [0, 1].

    Example:
        >>> from torchperiscope.geometry import Geometry, ScenePlane, Wall
        >>> from torchperiscope.occluders import card
        >>> g = Geometry(ScenePlane((-0.5, 1.5), (0.3, 1.5), (3, 5)), Wall(1.0, (0, 1), (0, 1), (21, 21)))
        >>> cfov_mask(g, card(0.1), torch.tensor([[0.45, 0.5, 0.45]]), samples=2)[0]
        tensor([[0., 0., 0., 0., 0.],
                [0., 1., 1., 1., 0.],
                [0., 1., 1., 1., 0.]], dtype=torch.float64)
    """
    V = _posed_vertices(geometry, occluder, pose)
    if isinstance(samples, bool) or int(samples) != samples or samples < 1:
        raise PeriscopeError(f"samples: expected a positive integer, got {samples!r}")
    wall = (
        geometry.wall
        if wall_resolution is None
        else replace(geometry.wall, resolution=tuple(wall_resolution))
    )
    src = grid_quadrature(geometry.scene, int(samples)).points.reshape(-1, 3)  # (N * S, 3)
    B, F, K = V.shape[:3]
    chunk = max(1, _CHUNK_ELEMENTS // (B * F * K * wall.resolution[1]))
    partial = torch.cat(
        [_partial_shadow(V, src[s0 : s0 + chunk], wall) for s0 in range(0, src.shape[0], chunk)], 1
    )
    h, w = geometry.scene.resolution
    return partial.reshape(B, h * w, -1).to(torch.float64).mean(-1).reshape(B, h, w)


def _partial_shadow(V: torch.Tensor, src: torch.Tensor, wall) -> torch.Tensor:
    """(B, S) bool: the hard shadow of ``V`` from each source covers some but not all wall samples.

    Exact on the wall grid (same edge lines and inclusive boundary as :func:`visibility` in hard
    mode) but by columns: the samples of column i inside a convex shadow are an index interval,
    found from the polygon's vertical slice at x_i, so the cost is O(W K) per part, not O(H W K).
    """
    H, W = wall.resolution
    dz, dx = wall.pixel_size
    xs, zs = wall.grid(V.dtype, V.device)
    proj = project(V[:, None], src[None, :, None, :], wall.depth)  # (B, S, F, K, 2)
    scale = torch.tensor([1 / dx, 1 / dz], dtype=V.dtype, device=V.device)
    lines = edge_lines(proj * scale).map(lambda t: t[..., None])
    alpha, beta, gamma, edge_ok, face_ok = lines[:5]  # (B, S, F, K, 1)
    u = xs / dx  # (W,) pixel units
    r = alpha * u + gamma  # an edge admits (u, v) iff r + beta v <= 0
    pos, neg = edge_ok & (beta > 0), edge_ok & (beta < 0)
    bound = -r / torch.where(pos | neg, beta, torch.ones_like(beta))
    v_hi = torch.where(pos, bound, math.inf).amin(3)  # (B, S, F, W)
    v_lo = torch.where(neg, bound, -math.inf).amax(3)
    feasible = (torch.where(edge_ok & (beta == 0), r <= 0, True).all(3) & face_ok) & (v_lo <= v_hi)
    v0 = float(zs[0]) / dz  # sample j sits at v = v0 - j
    a = torch.ceil(v0 - v_hi).clamp(min=0)
    b = torch.floor(v0 - v_lo).clamp(max=H - 1)
    hit = feasible & (a <= b)  # (B, S, F, W): column i holds shadowed samples a..b of part f
    any_shadow = hit.flatten(2).any(-1)
    a = torch.where(hit, a, -1.0)
    b = torch.where(hit, b, -1.0)
    a, order = torch.sort(a, dim=2)
    reach = torch.cummax(torch.gather(b, 2, order), dim=2).values  # furthest row covered so far
    gap = a[:, :, 1:] > reach[:, :, :-1] + 1
    covered = (a[:, :, 0] <= 0) & ~gap.any(2) & (reach[:, :, -1] >= H - 1)  # (B, S, W)
    return any_shadow & ~covered.all(-1)


def _cross(o, a, b):
    return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])


def _convex_hull(points: np.ndarray) -> np.ndarray:
    """Counter-clockwise convex hull (Andrew's monotone chain) of (P, 2) points, collinear points dropped."""
    pts = np.unique(np.asarray(points, dtype=np.float64), axis=0)
    if len(pts) <= 2:
        return pts
    scale = float(np.ptp(pts, axis=0).max()) or 1.0
    tol = 1e-12 * scale * scale

    def chain(seq):
        out: list[np.ndarray] = []
        for p in seq:
            while len(out) >= 2 and _cross(out[-2], out[-1], p) <= tol:
                out.pop()
            out.append(p)
        return out

    lower, upper = chain(pts), chain(pts[::-1])
    return np.asarray(lower[:-1] + upper[:-1])


def _clip_rect(poly: np.ndarray, x: tuple[float, float], z: tuple[float, float]) -> np.ndarray:
    """Sutherland–Hodgman clip of a convex (P, 2) polygon to the rectangle x x z."""
    out = [tuple(p) for p in poly]
    for axis, bound, keep_ge in ((0, x[0], True), (0, x[1], False), (1, z[0], True), (1, z[1], False)):
        if not out:
            break
        src, out = out, []
        for i, cur in enumerate(src):
            prev = src[i - 1]
            cin = cur[axis] >= bound if keep_ge else cur[axis] <= bound
            pin = prev[axis] >= bound if keep_ge else prev[axis] <= bound
            if cin != pin:
                t = (bound - prev[axis]) / (cur[axis] - prev[axis])
                out.append(tuple(prev[k] + t * (cur[k] - prev[k]) for k in range(2)))
            if cin:
                out.append(cur)
    return _convex_hull(np.asarray(out)) if len(out) >= 3 else np.zeros((0, 2))


def cfov_polygon(
    geometry: Geometry,
    occluder: Occluder,
    pose: torch.Tensor,
    *,
    clip: bool = False,
    per_part: bool = False,
) -> list:
    """Boundary of the CFOV on y = 0, found by projecting the camera FOV through the occluder (Fig. 2).

    For a planar convex part with vertices ``o`` (0 < o_y < D), a source ``s`` sees part of the
    part's shadow inside the FOV iff ``s`` lies in the convex hull of the points
    ``p + (o - p) D / (D - o_y)`` over FOV corners ``p`` and vertices ``o`` (the line from a wall
    point through an occluder point, continued to the scene plane; the set is convex because
    convex combinations of such lines are again such lines).

    Simplifications, on purpose: with several parts the hull of *all* parts' points is returned
    (a superset of the union; exact when, as for the D11 card on its bar, the smaller parts'
    regions stick out only below the floor or inside the larger one) unless ``per_part=True``;
    and the (rare) region where the shadow covers the whole FOV, a hole for sources right behind
    a large occluder close to the scene, is not cut out -- :func:`cfov_mask` does both exactly.

    Args:
        clip: clip each polygon to the scene rectangle (it may become empty, shape (0, 2)).
        per_part: return one polygon per occluder part instead of their hull.
    Returns:
        A list over the pose batch of (P, 2) float64 arrays of (x, z) in metres, counter-clockwise,
        not closed (or, with ``per_part``, of lists of such arrays).

    Example:
        >>> from torchperiscope.geometry import Geometry, ScenePlane, Wall
        >>> from torchperiscope.occluders import card
        >>> g = Geometry(ScenePlane((-0.5, 1.5), (0.3, 1.5), (3, 5)), Wall(1.0, (0, 1), (0, 1), (21, 21)))
        >>> cfov_polygon(g, card(0.1), torch.tensor([[0.45, 0.5, 0.45]]))[0].round(6) + 0.0
        array([[-0.1, -0.1],
               [ 1.1, -0.1],
               [ 1.1,  1.1],
               [-0.1,  1.1]])
    """
    V = _posed_vertices(geometry, occluder, pose).numpy()
    valid = occluder.valid.numpy()
    D = geometry.depth
    (x0, x1), (z0, z1) = geometry.wall.x, geometry.wall.z
    corners = np.array([[x0, D, z0], [x1, D, z0], [x1, D, z1], [x0, D, z1]])
    out = []
    for b in range(V.shape[0]):
        parts = []
        for f in range(V.shape[1]):
            o = V[b, f, valid[f]]  # (k, 3)
            t = D / (D - o[:, 1])
            s = corners[None] + (o[:, None] - corners[None]) * t[:, None, None]  # (k, 4, 3)
            parts.append(s[..., [0, 2]].reshape(-1, 2))
        polys = [_convex_hull(p) for p in parts] if per_part else [_convex_hull(np.concatenate(parts))]
        if clip:
            polys = [_clip_rect(p, geometry.scene.x, geometry.scene.z) for p in polys]
        out.append(polys if per_part else polys[0])
    return out


def scene_extent(geometry: Geometry) -> tuple[float, float, float, float]:
    """``imshow`` extent ``(x_max, x_min, z_min, z_max)`` of a scene image (column 0 = largest x,
    row 0 = largest z, default ``origin='upper'``): data coordinates become metres, x increasing
    to the left as the hidden plane is seen from the wall."""
    (x0, x1), (z0, z1) = geometry.scene.x, geometry.scene.z
    return (x1, x0, z0, z1)


def plot_cfov(
    ax,
    geometry: Geometry,
    polygon,
    *,
    color: str = "red",
    linestyle: str = "--",
    linewidth=1.5,
    keep_limits: bool = True,
    **kwargs,
):
    """Draw CFOV boundaries (red dashed) on an axis showing a scene image in metres.

    Show the image with ``ax.imshow(img, extent=scene_extent(geometry))`` first. ``polygon`` is one
    (P, 2) array of (x, z) or a list of them (e.g. ``cfov_polygon(...)[b]`` with ``per_part``).
    With ``keep_limits`` the axis is limited to the scene rectangle (x inverted), so only the
    boundary's part over the scene shows. Extra keyword arguments go to ``ax.plot``.
    Returns the list of ``Line2D`` drawn.
    """
    polys = [polygon] if isinstance(polygon, np.ndarray) else list(polygon)
    lines = []
    for p in polys:
        p = np.asarray(p, dtype=np.float64)
        if p.ndim != 2 or p.shape[1] != 2:
            raise PeriscopeError(f"polygon: expected (P, 2) arrays of (x, z), got shape {p.shape}")
        if len(p) == 0:
            continue
        closed = np.concatenate([p, p[:1]])
        lines += ax.plot(
            closed[:, 0], closed[:, 1], color=color, linestyle=linestyle, linewidth=linewidth, **kwargs
        )
    if keep_limits:
        x_max, x_min, z_min, z_max = scene_extent(geometry)
        ax.set_xlim(x_max, x_min)
        ax.set_ylim(z_min, z_max)
    return lines


# ----------------------------------------------------------------------------------------------
# Cramér–Rao bound
# ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class CRBResult:
    """Per-pixel Cramér–Rao bounds of ``y = A f + noise`` (eq. 9) and the spectrum behind them.

    Shapes are for a batched A (B, M, N); an unbatched A (M, N) drops the leading B.

    Attributes:
        variance: (B, N) ``sigma^2 [(A^T A)^{-1}]_nn``, float64; ``inf`` where not ``estimable``.
        estimable: (B, N) bool: pixel n has (numerically) no weight in A's null space.
        variance_floor: (B, N) finite-where-possible lower bound: ``variance`` where estimable,
            else ``sigma^2 (sum_{k<r} V_nk^2 / s_k^2 + null_weight_n / (rtol s_1)^2)``; use it to
            display "huge" entries (it is what the unresolved part is at least).
        null_weight: (B, N) ``sum_{k>=r} V_nk^2`` over the numerically null right singular vectors.
        singular_values: (B, min(M, N)) descending.
        rank: (B,) numerical rank r (singular values > ``rtol * s_1``).
        condition: (B,) ``s_1 / s_N`` as computed (``inf`` when M < N); a value above
            ``1 / rtol`` only says "numerically singular" (then ``rank < N``).
        ill_posed: (B,) bool, ``rank < N``.
        sigma, rtol: the noise level and relative singular value cut-off used.
    """

    variance: torch.Tensor
    estimable: torch.Tensor
    variance_floor: torch.Tensor
    null_weight: torch.Tensor
    singular_values: torch.Tensor
    rank: torch.Tensor
    condition: torch.Tensor
    ill_posed: torch.Tensor
    sigma: float
    rtol: float

    def image(self, resolution: tuple[int, int], field: str = "variance") -> torch.Tensor:
        """A per-pixel field (``variance``, ``variance_floor``, ``estimable``, ``null_weight``)
        reshaped to (B, h, w) (row-major, the scene convention of :mod:`torchperiscope.geometry`)."""
        if field not in ("variance", "variance_floor", "estimable", "null_weight"):
            raise PeriscopeError(f"field: expected a per-pixel field name, got {field!r}")
        x = getattr(self, field)
        h, w = (int(v) for v in resolution)
        if h * w != x.shape[-1]:
            raise PeriscopeError(f"resolution: {h} x {w} does not hold N = {x.shape[-1]} pixels")
        return x.reshape(*x.shape[:-1], h, w)

    def __repr__(self) -> str:
        v = self.variance
        fin = v[torch.isfinite(v)]
        rng = f"[{float(fin.min()):.3g}, {float(fin.max()):.3g}]" if fin.numel() else "none"
        return (
            f"CRBResult(shape={tuple(v.shape)}, sigma={self.sigma:g}, rank={self.rank.tolist()}, "
            f"condition={[f'{c:.3g}' for c in self.condition.reshape(-1).tolist()]}, "
            f"estimable={int(self.estimable.sum())}/{self.estimable.numel()}, finite range={rng})"
        )


def crb(
    A: torch.Tensor, sigma: float = 1.0, *, rtol: float | None = None, null_tol: float = 1e-8
) -> CRBResult:
    """Cramér–Rao bound for every scene pixel, ``sigma^2 [(A^T A)^{-1}]_nn`` (paper eq. 9).

    Computed in float64 from the SVD ``A = U S V^T`` as ``sigma^2 sum_k V_nk^2 / s_k^2`` (non-negative
    by construction; ``A^T A`` is never formed, which would square the condition number).

    Singular values at or below ``rtol * s_1`` carry no information in the input's precision. Pixels
    with weight ``sum_{k>=r} V_nk^2 > null_tol`` on those directions cannot be estimated: their
    ``variance`` is ``inf`` (and ``estimable`` False, ``ill_posed`` True) rather than a number made
    of rounding errors. For the others the sum runs over the resolved ``k < r``, which equals the
    exact value when A has full numerical rank and is otherwise a (still valid) lower bound.

    Args:
        A: (B, M, N) or (M, N) transport matrices (any real dtype; the default ``rtol`` follows
            its precision). No gradients flow: this is an analysis tool.
        sigma: noise standard deviation, in the units of ``A f``.
        rtol: relative cut-off; default ``max(M, N) * eps(A.dtype)`` (NumPy's ``matrix_rank``).
            Pass the relative accuracy of A when it is known to be worse.
        null_tol: largest null-space weight still treated as zero (default ~ sqrt(eps)).

    Example:
        >>> A = torch.tensor([[1.0, 0.0], [0.0, 2.0], [0.0, 0.0]], dtype=torch.float64)
        >>> crb(A, sigma=2.0).variance
        tensor([4., 1.], dtype=torch.float64)
    """
    A, unbatched = as_batch(A, 3, "A")
    if not isinstance(A, torch.Tensor) or A.ndim != 3:
        raise PeriscopeError(
            f"A: expected shape (B, M, N) or (M, N), got "
            f"{tuple(A.shape) if isinstance(A, torch.Tensor) else type(A).__name__}"
        )
    b = check_shape(A, ["B", "M", "N"], "A")
    if A.is_complex():
        raise PeriscopeError("A: expected a real matrix, got a complex dtype")
    if min(b.values()) < 1:
        raise PeriscopeError(f"A: expected non-empty dimensions, got {tuple(A.shape)}")
    check_finite(A, "A")
    sigma = _check_sigma(sigma)
    B, M, N = b["B"], b["M"], b["N"]
    if A.is_floating_point() and A.dtype.itemsize < 4:
        raise PeriscopeError(f"A: expected float32 or float64 (the bound is an SVD), got {A.dtype}")
    eps = torch.finfo(A.dtype).eps if A.is_floating_point() else torch.finfo(torch.float64).eps
    rtol = max(M, N) * eps if rtol is None else check_positive(rtol, "rtol")
    if rtol >= 1:
        raise PeriscopeError(f"rtol: expected a relative tolerance < 1, got {rtol!r}")
    null_tol = check_positive(null_tol, "null_tol", strict=False)

    A64 = A.detach().to(torch.float64)
    if M >= N:
        R = torch.linalg.qr(A64, mode="r").R  # (B, N, N): same singular values and V, cheaper SVD
        _, S, Vh = torch.linalg.svd(R)
    else:
        _, S, Vh = torch.linalg.svd(A64, full_matrices=True)  # Vh (B, N, N) spans the null space too
    S_full = torch.zeros(B, N, dtype=torch.float64, device=A.device)
    S_full[:, : S.shape[-1]] = S
    s1 = S_full[:, 0]
    cut = rtol * s1
    resolved = (S_full > cut[:, None]) & (S_full > 0)
    V2 = Vh.transpose(-1, -2) ** 2  # (B, N, k): V_nk^2
    inv_s2 = torch.where(resolved, 1.0 / torch.where(resolved, S_full, torch.ones_like(S_full)) ** 2, 0.0)
    var_res = sigma**2 * (V2 * inv_s2[:, None, :]).sum(-1)
    null_w = (V2 * (~resolved)[:, None, :].to(V2.dtype)).sum(-1)
    estimable = null_w <= null_tol
    inf = torch.full_like(var_res, math.inf)
    variance = torch.where(estimable, var_res, inf)
    cut2 = (cut**2)[:, None]
    extra = torch.where(cut2 > 0, sigma**2 * null_w / torch.where(cut2 > 0, cut2, torch.ones_like(cut2)), inf)
    floor = torch.where(estimable, var_res, var_res + extra)
    s_min = S_full[:, -1]
    condition = torch.where(
        s_min > 0, s1 / torch.where(s_min > 0, s_min, torch.ones_like(s_min)), torch.full_like(s1, math.inf)
    )
    rank = resolved.sum(-1)
    res = CRBResult(variance, estimable, floor, null_w, S, rank, condition, rank < N, sigma, float(rtol))
    if unbatched:
        res = CRBResult(
            *(
                getattr(res, k)[0]
                for k in (
                    "variance",
                    "estimable",
                    "variance_floor",
                    "null_weight",
                    "singular_values",
                    "rank",
                    "condition",
                    "ill_posed",
                )
            ),
            sigma,
            float(rtol),
        )
    return res


@dataclass(frozen=True)
class CRBMap:
    """CRB maps with and without the occluder, with the CFOV (from :func:`crb_map`).

    Attributes:
        occluded: (B, h, w) CRB with the occluder (``inf`` where not estimable).
        unoccluded: (B, h, w) CRB without it (the same map repeated over the pose batch).
        cfov: (B, h, w) CFOV fraction per patch (:func:`cfov_mask`).
        polygon: per pose, the CFOV boundary (:func:`cfov_polygon`).
        result, result_free: the full :class:`CRBResult` (batch B and 1).
    """

    occluded: torch.Tensor
    unoccluded: torch.Tensor
    cfov: torch.Tensor
    polygon: list
    result: CRBResult
    result_free: CRBResult

    def summary(self, threshold: float = 0.5) -> list[dict]:
        """Per pose: medians of ``variance_floor`` inside (cfov > threshold) and outside the CFOV,
        with and without the occluder, pixel counts and estimable fractions (plain floats; an
        empty region gives NaN)."""
        h, w = self.occluded.shape[-2:]
        out = []
        for b in range(self.occluded.shape[0]):
            inside = self.cfov[b] > threshold
            row = {"n_in": int(inside.sum()), "n_out": int((~inside).sum())}
            for name, res, bb in (("occluded", self.result, b), ("unoccluded", self.result_free, 0)):
                fl = res.image((h, w), "variance_floor")[bb]
                est = res.image((h, w), "estimable")[bb]
                for side, m in (("in", inside), ("out", ~inside)):
                    row[f"{name}_median_{side}"] = float(fl[m].median()) if bool(m.any()) else math.nan
                    row[f"{name}_estimable_{side}"] = (
                        float(est[m].double().mean()) if bool(m.any()) else math.nan
                    )
            out.append(row)
        return out


def crb_map(
    geometry: Geometry,
    occluder: Occluder,
    pose: torch.Tensor,
    *,
    quadrature=4,
    sigma: float = 1.0,
    emitter=(0.0, 0.0),
    rtol: float | None = None,
    null_tol: float = 1e-8,
    cfov_samples: int = 4,
) -> CRBMap:
    """CRB maps of a geometry with and without the posed occluder, and its CFOV (paper Figs. 3-4).

    Builds ``A`` with :func:`~torchperiscope.transport.transport_matrix` in float64 (hard
    visibility; ``quadrature`` and ``emitter`` as there), then :func:`crb` on both.

    Example:
        >>> from torchperiscope.geometry import Geometry, ScenePlane, Wall
        >>> from torchperiscope.occluders import card_with_bar
        >>> wall = Wall(1.03, (0.521, 0.9582), (0.048, 0.4852), (21, 21))
        >>> g = Geometry(ScenePlane((-0.4, 1.0), (0.0, 1.0), (5, 7)), wall)
        >>> m = crb_map(g, card_with_bar(0.075), torch.tensor([[0.475, 0.570, 0.214]]), quadrature=2)
        >>> s = m.summary()[0]
        >>> s["occluded_median_out"] / s["occluded_median_in"] > 1e6
        True
    """
    from .transport import transport_matrix

    pose = check_pose(pose).to(torch.float64)
    kw = dict(quadrature=quadrature, emitter=emitter, dtype=torch.float64)
    A = transport_matrix(geometry, occluder, pose, **kw)
    A0 = transport_matrix(geometry, None, None, **kw)
    res = crb(A, sigma, rtol=rtol, null_tol=null_tol)
    res0 = crb(A0, sigma, rtol=rtol, null_tol=null_tol)
    hw = geometry.scene.resolution
    B = pose.shape[0]
    return CRBMap(
        occluded=res.image(hw),
        unoccluded=res0.image(hw).expand(B, *hw),
        cfov=cfov_mask(geometry, occluder, pose, samples=cfov_samples),
        polygon=cfov_polygon(geometry, occluder, pose),
        result=res,
        result_free=res0,
    )


# ----------------------------------------------------------------------------------------------
# Cramér–Rao bound of the occluder pose
# ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class PoseCRB:
    """Cramér–Rao bound of the occluder pose (from :func:`pose_crb`).

    Attributes:
        covariance: (B, P, P) inverse efficient Fisher information, in m^2 (rad^2 for rotations).
        fisher: (B, P, P) efficient Fisher information (nuisances profiled out).
        std: (B, P) ``sqrt(diag(covariance))``: m for x, y, z (rad for rotations).
        nuisances: the number of nuisance parameters (per channel: background terms, the gain or the
            free patches; the shared shift).
        sigma: the noise standard deviation used.
    """

    covariance: torch.Tensor
    fisher: torch.Tensor
    std: torch.Tensor
    nuisances: int
    sigma: float

    def within(self, radius: float, samples: int = 200_000, seed: int = 0) -> torch.Tensor:
        """(B,) probability that a Gaussian error with this covariance has a translation
        ``||(dx, dy, dz)||`` of at most ``radius`` metres (Monte Carlo, ``samples`` draws from a
        seeded generator: about +- 0.002)."""
        radius = check_positive(radius, "radius")
        samples = check_int(samples, "samples")
        gen = torch.Generator().manual_seed(seed)
        C = self.covariance[:, :3, :3]
        L = torch.linalg.cholesky(C)
        e = torch.randn(C.shape[0], samples, 3, generator=gen, dtype=C.dtype).to(C.device) @ L.mT
        return (e.norm(dim=-1) <= radius).to(C.dtype).mean(-1)


NOISE_SAMPLES = 2**20  # noise_sigma's medians: a regular stride through more residuals than this


def noise_sigma(photo: torch.Tensor, valid: torch.Tensor | None = None) -> torch.Tensor:
    """Robust per-channel estimate (B, C) of a photo's white-noise standard deviation per pixel.

    The residual ``r = y - (mean of the 4 neighbours)`` at pixels whose 5-point stencil is valid has
    variance ``1.25 sigma^2`` under white noise, and a wall photo is smooth but for its penumbrae,
    so ``sigma = 1.4826 MAD(r) / sqrt(1.25)``: the median ignores the edges' minority. Smooth
    curvature and unresolved texture bias it up, never down, for noise that is not white (a
    demosaiced or compressed photo) it is a typical level, for shot noise a mid-brightness one.
    The medians take at most about ``2 NOISE_SAMPLES`` residuals per channel (every k-th of a larger photo).

    Args:
        photo: (B, C, H, W) linear photos, H, W >= 3.
        valid: optional (B | 1, 1, H, W) bool mask of usable pixels.

    Example:
        >>> gen = torch.Generator().manual_seed(0)
        >>> y = 0.01 * torch.randn(1, 3, 101, 99, generator=gen, dtype=torch.float64)
        >>> s = noise_sigma(y + torch.linspace(0, 1, 99, dtype=torch.float64))
        >>> bool(((s - 0.01).abs() < 0.0005).all())
        True
    """
    dims = check_shape(photo, ["B", "C", "H", "W"], "photo")
    if dims["H"] < 3 or dims["W"] < 3:
        raise PeriscopeError(f"photo: expected at least 3 x 3 pixels, got {dims['H']} x {dims['W']}")
    check_finite(photo, "photo")
    y = photo.double()
    r = y[..., 1:-1, 1:-1] - 0.25 * (
        y[..., :-2, 1:-1] + y[..., 2:, 1:-1] + y[..., 1:-1, :-2] + y[..., 1:-1, 2:]
    )
    keep = torch.ones_like(r[:1, :1], dtype=torch.bool)
    if valid is not None:
        check_shape(valid, ["S", 1, dims["H"], dims["W"]], "valid")
        check_batch(valid, dims["B"], "valid", " (the photo batch)")
        v = valid.bool()
        keep = (
            v[..., 1:-1, 1:-1] & v[..., :-2, 1:-1] & v[..., 2:, 1:-1] & v[..., 1:-1, :-2] & v[..., 1:-1, 2:]
        )
    keep = keep.expand_as(r).flatten(-2)
    if int(keep.sum(-1).min()) < 25:
        raise PeriscopeError("photo: fewer than 25 valid 3 x 3 neighbourhoods to estimate the noise from")
    r = torch.where(keep, r.flatten(-2), torch.nan)
    r = r[..., :: max(1, r.shape[-1] // NOISE_SAMPLES)]  # a regular stride through a large photo
    dev = (r - r.nanmedian(-1, keepdim=True).values).abs()
    return 1.4826 * dev.nanmedian(-1).values / math.sqrt(1.25)


def _check_sigma(sigma) -> float:
    """A noise level whose variance is a normal float64 (1e200 overflowed ``sigma ** 2``)."""
    sigma = check_positive(sigma, "sigma")
    if not sys.float_info.min < sigma * sigma < math.inf:
        raise PeriscopeError(f"sigma: expected a noise level whose square is a normal float, got {sigma!r}")
    return sigma


def _channel_sigma(sigma, C: int) -> torch.Tensor:
    """A noise level per channel (C,) float64 from one number or ``C`` of them (each as
    :func:`_check_sigma`)."""
    values = sigma.tolist() if isinstance(sigma, torch.Tensor) else sigma
    values = [values] if not isinstance(values, list | tuple) else list(values)
    if len(values) not in (1, C):
        raise PeriscopeError(f"sigma: expected one noise level or {C} (one per channel), got {len(values)}")
    out = torch.tensor([_check_sigma(v) for v in values], dtype=torch.float64)
    return out.expand(C)


def rebinned_sigma(sigma, source: tuple[int, int], target: tuple[int, int]):
    """White noise of standard deviation ``sigma`` per pixel of a ``source`` (H, W) photo, as white
    noise of the ``target`` (h, w) grid once area-binned (:func:`~torchperiscope.geometry.area_resample`):
    ``sigma sqrt(h w / (H W))``; k x k binning divides it by k, exactly. A fractional ratio leaves
    noise that is not white: this is its level for smooth components (a mean over many target
    pixels keeps the variance of the source pixels it averages), which the gain test and the
    falloff part of the pose bound see; the per-pixel variance is lower (126 -> 32: 0.233 sigma, not
    0.254; 120 -> 100: 0.611, not 0.833) and neighbours correlate, so a reduced chi-square over all
    residual degrees of freedom then reads below 1 (0.53-0.82 measured on such null photos). Works
    on floats and tensors; refuses upsampling."""
    H, W = (check_int(n, "source") for n in source)
    h, w = (check_int(n, "target") for n in target)
    if h > H or w > W:
        raise PeriscopeError(f"target: expected no finer a grid than the source {(H, W)}, got {(h, w)}")
    return sigma * math.sqrt(h * w / (H * W))


def fit_chi2(
    photo: torch.Tensor,
    geometry: Geometry,
    occluder: Occluder,
    pose: torch.Tensor,
    sigma,
    *,
    valid: torch.Tensor | None = None,
    background: int | None = 0,
    nuisance: torch.Tensor | None = None,
    gain: int | None = None,
    quadrature: int = 2,
    width: float = 0.5,
    emitter=(0.0, 0.0),
) -> torch.Tensor:
    """Reduced chi-square (C,) of the least-squares fit of one photo by the model at ``pose``:
    ``RSS_c / (sigma^2 (m - p))`` per channel, with the scene free on ``geometry``'s grid, a free
    wall polynomial of degree ``background`` (None: none) and free amplitudes of ``nuisance``
    images; ``m`` valid pixels, ``p`` free parameters. About 1 when the model explains the photo
    down to white noise of standard deviation ``sigma``; well above 1 when it misses structure
    (geometry, occluder, emitter profile, light it does not model), and then :func:`pose_crb`'s
    bound, which assumes the model, is optimistic.

    Args:
        photo: (1, C, H, W), area-binned to ``geometry.wall.resolution`` inside.
        geometry, occluder, pose: the model and a pose (1, 3 | 6).
        sigma: noise standard deviation per pixel of ``geometry.wall.resolution``: a number, or
            one per channel (C,).
        valid: optional (1, 1, H, W) bool mask at the photo's resolution.
        nuisance: optional (1, K, H, W) wall images at the photo's resolution.
        gain: degree of a free smooth wall gain multiplying the model, linearized about the fit
            without it (the columns ``x^i z^j`` times the fitted image, per channel; as
            :func:`torchperiscope.localization.localization_score`'s ``gain``).
    """
    sigma = _channel_sigma(sigma, check_shape(photo, [1, "C", "H", "W"], "photo")["C"])
    rss, dof, _, _ = _fits(
        photo, geometry, occluder, pose, valid, background, nuisance, gain, quadrature, width, emitter
    )
    return rss[-1] / (sigma.to(rss.device) ** 2 * dof[-1])


@dataclass
class GainTest:
    """Does a smooth wall gain explain what the model leaves in the photo? (:func:`gain_test`)

    ``chi2`` (C,): reduced chi-square of the fit without a gain (:func:`fit_chi2`); ``delta`` (C,):
    the drop of chi-square (in noise variances, not reduced) when the gain's ``dof`` terms per
    channel join; ``p_value``: the chance of a drop at least as large over all channels if the
    photo had no such gain (chi-square with ``C * dof`` degrees of freedom); ``range`` (C,): the
    fitted gain's peak-to-peak variation over the valid wall (0.05: 5 %), the size of the effect
    where ``p_value`` gives its significance; ``range_se`` (C,): the range that noise of ``sigma``
    alone gives, in scale (twice the fitted gain's largest standard error at a pixel; on photos
    without a gain the range's median over noise draws is 0.7-0.8 of it). A range below
    ``RESOLVED_RANGE`` times its ``range_se`` is no size: the photo does not resolve the gain, as
    where a free wall ``background`` of high degree spans most of the gain's columns (the gain
    times the photo's smooth part is a smooth wall image itself) and the coefficients left follow
    the noise and the model's own error (:meth:`resolved_range`)."""

    chi2: torch.Tensor
    delta: torch.Tensor
    dof: int
    p_value: float
    range: torch.Tensor
    range_se: torch.Tensor
    coefficients: torch.Tensor

    def resolved(self) -> torch.Tensor:
        """(C,) bool: the channels whose ``range`` exceeds ``RESOLVED_RANGE`` times their
        ``range_se`` (the photo resolves their gain)."""
        return self.range > RESOLVED_RANGE * self.range_se

    def resolved_range(self) -> float:
        """The largest channel's ``range`` among those above ``RESOLVED_RANGE`` times their
        ``range_se`` (0.0 where none is): the gain's size where the photo resolves it."""
        return resolved_range(self.range.tolist(), self.range_se.tolist())


# a gain's range counts as its size beyond this many times range_se (noise alone passed it in 3 of
# 240 channels: tests/test_analysis.py's photo, 20 draws, a free background of degree 0, 2, 4, 6)
RESOLVED_RANGE = 2.0


def resolved_range(ranges, ses) -> float:
    """:meth:`GainTest.resolved_range` from the lists a run's ``result.json`` keeps."""
    return max([r for r, s in zip(ranges, ses, strict=True) if r > RESOLVED_RANGE * s], default=0.0)


def gain_test(
    photo: torch.Tensor,
    geometry: Geometry,
    occluder: Occluder,
    pose: torch.Tensor,
    sigma,
    *,
    degree: int = 2,
    valid: torch.Tensor | None = None,
    background: int | None = 0,
    nuisance: torch.Tensor | None = None,
    quadrature: int = 2,
    width: float = 0.5,
    emitter=(0.0, 0.0),
) -> GainTest:
    """Likelihood-ratio test of a free smooth wall gain of ``degree`` (as :func:`fit_chi2`'s
    ``gain``) at ``pose``: lens vignetting or an uneven wall that the photo was not corrected for.
    Arguments as :func:`fit_chi2`. A small ``p_value`` says the photometry is off, and with it the
    pose: a model that trusts the falloff reads a few per cent of vignetting as centimetres of
    occluder position, and at that wrong pose the fit looks good (reduced chi-square near 1) while
    the gain still explains significantly more (experiments/mismatch.py). A pose off the truth
    leaves a smooth residual too, so the test also fires there with the photometry right (a
    simulated D11 photo: p = 0 at an estimate 11.7 mm off, 0.97 at the truth)."""
    sigma = _channel_sigma(sigma, check_shape(photo, [1, "C", "H", "W"], "photo")["C"])
    degree = check_int(degree, "degree", what="a polynomial degree")
    rss, dof, nq, (span, unit_se, coef) = _fits(
        photo, geometry, occluder, pose, valid, background, nuisance, degree, quadrature, width, emitter
    )
    sigma = sigma.to(rss.device)
    delta = (rss[0] - rss[1]) / sigma**2
    k = photo.shape[1] * nq
    p = float(torch.special.gammaincc(torch.tensor(k / 2, dtype=torch.float64), delta.sum().clamp_min(0) / 2))
    return GainTest(rss[0] / (sigma**2 * dof[0]), delta, nq, p, span, 2 * sigma * unit_se, coef)


def _fits(photo, geometry, occluder, pose, valid, background, nuisance, gain, quadrature, width, emitter):
    """Least-squares fits of one photo at ``pose`` (see :func:`fit_chi2`): residual sums of squares
    and degrees of freedom per channel, (k, C) each, k = 1 without ``gain`` and 2 with it (the fit
    without the gain first), the number of gain terms per channel and, with ``gain``, the fitted
    gain's peak-to-peak range per channel (C,) and its largest standard error at a pixel under
    white noise of unit variance (C,) (None without ``gain``)."""
    from .camera import bin_area
    from .geometry import area_resample
    from .transport import Transport

    dims = check_shape(photo, [1, "C", "H", "W"], "photo")
    check_finite(photo, "photo")
    if isinstance(pose, torch.Tensor) and pose.ndim == 2 and pose.shape[0] != 1:
        raise PeriscopeError(f"pose: expected one pose (1, 3 | 6) for the one photo, got {tuple(pose.shape)}")
    background = check_int(background, "background", 0, optional=True, what="a polynomial degree")
    if gain is not None:
        check_int(gain, "gain", what="a polynomial degree")
    res = geometry.wall.resolution
    y, v = bin_area(photo[0].double(), None if valid is None else valid[0], res)
    A = Transport(geometry, occluder, **_soft_model(quadrature, width, emitter, y.device)).matrix(pose)[0]
    cols = [A]
    if background is not None:
        cols.append(polynomial_basis(*res, background, True, torch.float64, y.device).flatten(-2).T)
    if nuisance is not None:
        check_shape(nuisance, [1, "K", dims["H"], dims["W"]], "nuisance")
        check_finite(nuisance, "nuisance")
        cols.append(area_resample(nuisance.double(), res)[0].flatten(-2).T)
    keep = v.flatten()
    if not bool(keep.any()):
        raise PeriscopeError(f"valid: no valid pixel left at the model wall {tuple(res)}")
    X, Y = torch.cat(cols, 1)[keep], y.flatten(-2).T[keep]  # (m, p), (m, C)
    U, s0 = _unit_range(X)
    fitted = U @ (U.T @ Y)
    rss, rank = [(Y - fitted).square().sum(0)], [torch.full((Y.shape[1],), U.shape[1])]
    nq = 0
    if gain is not None:  # per channel: the gain's columns come from that channel's fit
        q = polynomial_basis(*res, gain, False, torch.float64, y.device).flatten(-2).T[keep]  # (m, nq)
        nq = q.shape[1]
        rss.append(torch.empty_like(rss[0]))
        rank.append(torch.empty_like(rank[0]))
        span, unit_se = torch.empty_like(rss[0]), torch.empty_like(rss[0])
        coef = rss[0].new_empty(Y.shape[1], nq)
        for c in range(Y.shape[1]):
            # the gain's columns beside the model's range (Frisch-Waugh: the joint fit's residual and
            # the gain's coefficients from the parts of the gain and the photo that U leaves)
            cols = q * fitted[:, c : c + 1]
            norm = cols.norm(dim=0).clamp_min(torch.finfo(cols.dtype).tiny)
            Ur, Sr, Vh = torch.linalg.svd((cols - U @ (U.T @ cols)) / norm, full_matrices=False)
            k = Sr > s0 * 1e-10
            Ur, Sr, Vh = Ur[:, k], Sr[k], Vh[k]
            left = Y[:, c] - fitted[:, c]
            proj = Ur.T @ left
            rss[1][c] = (left - Ur @ proj).square().sum()
            rank[1][c] = U.shape[1] + Ur.shape[1]
            dg = (q / norm) @ Vh.T / Sr  # (m, r): the gain per unit of each projection of the photo
            coef[c] = (Vh.T @ (proj / Sr)) / norm
            g = q @ coef[c]
            span[c] = g.max() - g.min()
            unit_se[c] = dg.norm(dim=1).max()  # the projections' noise is white: Ur is orthonormal
    dof = X.shape[0] - torch.stack(rank)
    if bool((dof < 1).any()):
        raise PeriscopeError(
            f"fit_chi2: {X.shape[0]} valid pixels leave no degrees of freedom for {int(dof.min())} unknowns"
        )
    return torch.stack(rss), dof.to(torch.float64), nq, None if gain is None else (span, unit_se, coef)


def _unit_range(X: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Orthonormal basis of the range of X (m, p) and its largest singular value, from an SVD of
    its unit-norm columns (poses whose shadow leaves the wall make X rank-deficient, condition
    ~1e15: a QR-based lstsq then returns rounding noise)."""
    X = X / X.norm(dim=0).clamp_min(torch.finfo(X.dtype).tiny)
    U, S, _ = torch.linalg.svd(X, full_matrices=False)
    return U[:, S > S[0] * 1e-10], S[0]


def _soft_model(quadrature, width: float, emitter, device) -> dict:
    """Transport options of the bounds' models: soft visibility of ``width`` pixels, float64."""
    return dict(
        quadrature=quadrature,
        visibility="soft",
        width=width,
        emitter=emitter,
        dtype=torch.float64,
        device=device,
    )


def _orth(X: torch.Tensor) -> torch.Tensor:
    """Orthonormal basis (M, r) of the columns of X (M, k), numerically dependent ones dropped."""
    if X.shape[-1] == 0:
        return X
    U, S, _ = torch.linalg.svd(X, full_matrices=False)
    return U[:, S > S[0] * 1e-12]


def _project_out(U: torch.Tensor, X: torch.Tensor) -> torch.Tensor:
    """X (..., M, k) minus its projection on the orthonormal columns of U (M, r)."""
    return X - U @ (U.mT @ X)


def _shifted(geometry: Geometry, dx: float, dz: float) -> Geometry:
    s = geometry.scene
    plane = ScenePlane((s.x[0] + dx, s.x[1] + dx), (s.z[0] + dz, s.z[1] + dz), s.resolution)
    return Geometry(plane, geometry.wall)


def pose_crb(
    geometry: Geometry,
    occluder: Occluder,
    pose: torch.Tensor,
    scene: torch.Tensor,
    sigma: float,
    *,
    gain: bool = True,
    shift: bool = True,
    background: int | None = 6,
    free_scene: bool = False,
    nuisance: torch.Tensor | None = None,
    quadrature: int = 2,
    width: float = 0.5,
    emitter=(0.0, 0.0),
    step: float = 1e-6,
) -> PoseCRB:
    """Cramér–Rao bound of the occluder pose from one photo ``y = g_c A(theta) f_c(. - s) + b_c +
    n`` of a known scene ``f``, per colour channel ``c``, white noise of standard deviation
    ``sigma``.

    Nuisances, estimated jointly and so costing information: a gain ``g_c`` per channel (``gain``),
    the scene's translation ``s = (s_x, s_z)`` in its plane (``shift``; one for all channels) and a
    polynomial background ``b_c`` of degree ``background`` per channel (None: no ambient light).
    With ``shift=False`` the bound credits the scene's exact placement with pose information: a
    translation of the occluder parallel to the wall is nearly a shift of the scene, and no
    estimator of an unknown scene has that placement (a scene model on a grid fakes it: its pose
    score is a lattice, :mod:`torchperiscope.localization`). With ``free_scene=False`` every other
    detail of the scene is taken as known, so the bound is optimistic for an unknown scene; with
    ``free_scene=True`` every patch value is a nuisance too (per channel): the bound of an estimator
    that reconstructs the scene on ``geometry``'s grid, ``scene`` being only the point at which it
    is evaluated (and with ``shift`` the grid moves with the scene, so its lattice is not counted).

    The pose derivatives are exact (forward-mode autograd through the soft visibility of width
    ``width`` wall pixels); the shift derivatives are central differences of ``step`` metres.

    Args:
        geometry: the photo's geometry (its wall resolution is the photo's pixels; scene
            resolution that of ``scene``).
        occluder, pose: the occluder and its true poses (B, 3|6).
        scene: (B | 1, C, h, w) linear radiance, scene convention.
        sigma: noise standard deviation per pixel at ``geometry.wall.resolution`` (binning k x k
            pixels divides it by k), in the units of the rendered photo.
        nuisance: optional (C, K, H, W) more wall images per channel with free amplitudes (e.g. an
            ambient frame whose brightness may have drifted).
        quadrature, emitter: transport model (:class:`~torchperiscope.transport.Transport`).

    Returns:
        :class:`PoseCRB`.

    Example:
        >>> from torchperiscope.geometry import Geometry, ScenePlane, Wall
        >>> from torchperiscope.occluders import card
        >>> g = Geometry(ScenePlane((0.021, 0.429), (0.136, 0.4445), (10, 10)),
        ...              Wall(1.03, (0.521, 0.9582), (0.048, 0.4852), (32, 32)))
        >>> f = torch.rand(1, 3, 10, 10, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
        >>> pose = torch.tensor([[0.52, 0.57, 0.30]], dtype=torch.float64)
        >>> known = pose_crb(g, card(0.05), pose, f, 1e-4, shift=False, background=None)
        >>> free = pose_crb(g, card(0.05), pose, f, 1e-4)
        >>> bool((free.std > known.std).all())
        True
    """
    from .transport import Transport

    if not isinstance(geometry, Geometry):
        raise PeriscopeError(f"geometry: expected a Geometry, got {type(geometry).__name__}")
    if not isinstance(occluder, Occluder):
        raise PeriscopeError(f"occluder: expected an Occluder, got {type(occluder).__name__}")
    pose = check_pose(pose).to(torch.float64)
    B, P = pose.shape
    dims = check_shape(scene, ["S", "C", *geometry.scene.resolution], "scene")
    check_batch(scene, B, "scene", " (the pose batch)")
    check_finite(scene, "scene")
    sigma = _check_sigma(sigma)
    step = check_positive(step, "step")
    background = check_int(background, "background", 0, optional=True, what="a polynomial degree")
    H, W = geometry.wall.resolution
    C = dims["C"]
    extra = torch.zeros(C, 0, H * W, dtype=torch.float64, device=pose.device)
    if nuisance is not None:
        check_shape(nuisance, [C, "K", H, W], "nuisance")
        check_finite(nuisance, "nuisance")
        extra = nuisance.to(device=pose.device, dtype=torch.float64).flatten(-2)
    scene = scene.to(device=pose.device, dtype=torch.float64)
    kw = _soft_model(quadrature, width, emitter, pose.device)
    T = Transport(geometry, occluder, **kw)
    moved = (
        [
            (
                Transport(_shifted(geometry, *d), occluder, **kw),
                Transport(_shifted(geometry, *(-v for v in d)), occluder, **kw),
            )
            for d in ((step, 0.0), (0.0, step))
        ]
        if shift
        else []
    )
    basis = (
        polynomial_basis(H, W, background, True, torch.float64, pose.device).reshape(-1, H * W).T
        if background is not None
        else torch.zeros(H * W, 0, dtype=torch.float64, device=pose.device)
    )
    M = H * W
    eye = torch.eye(P, dtype=torch.float64, device=pose.device)
    eye_c = torch.eye(C, dtype=torch.float64, device=pose.device)
    fisher = torch.zeros(B, P, P, dtype=torch.float64, device=pose.device)
    nuis = 0
    for b in range(B):
        f = scene[b : b + 1] if dims["S"] > 1 else scene
        th = pose[b : b + 1]

        # all P tangents in one vmapped forward-mode pass (about half the time of P separate jvps)
        def tangent(v, f=f, th=th):
            return torch.func.jvp(lambda p: T(f, p), (th,), (v[None],))[1][0]

        J = torch.func.vmap(tangent)(eye).reshape(P, C, M).permute(1, 2, 0)
        # nuisances shared by the channels' blocks (the background; the scene's patches when free) ...
        S0 = torch.cat([basis, T.matrix(th)[0]], 1) if free_scene else basis
        # ... and those coupling or singling out channels (C, M, k1): the gains and ``nuisance``
        # images (one channel each), the common shift
        own = extra.mT  # (C, M, K) images that each weigh on their own channel only
        if gain:
            own = torch.cat([T(f, th)[0].reshape(C, M, 1), own], -1)
        S1 = [(own[..., None] * eye_c[:, None, None, :]).reshape(C, M, -1)]
        S1 += [((plus(f, th) - minus(f, th)) / (2 * step))[0].reshape(C, M, 1) for plus, minus in moved]
        S1 = torch.cat(S1, -1)
        U0 = _orth(S0)
        J, S1 = _project_out(U0, J), _project_out(U0, S1)
        U1 = _orth(S1.reshape(C * M, -1))
        J = _project_out(U1, J.reshape(C * M, P))
        J = J / sigma
        fisher[b] = J.T @ J
        nuis = C * S0.shape[1] + S1.shape[-1]
        if nuis + P >= C * M:
            raise PeriscopeError(
                f"pose_crb: {nuis} nuisance terms and {P} pose parameters leave no information in "
                f"{C} x {M} pixel values; lower the background degree or the scene resolution"
            )
    fisher = 0.5 * (fisher + fisher.mT)
    if not bool(torch.isfinite(fisher).all()):
        raise PeriscopeError(f"sigma: {sigma:g} puts the Fisher information out of floating-point range")
    evals = torch.linalg.eigvalsh(fisher)
    if bool((evals[:, 0] <= evals[:, -1] * 1e-14).any()):
        raise PeriscopeError(
            "pose_crb: the photo carries no information on some pose direction (singular Fisher "
            "information); the occluder casts no usable shadow here"
        )
    cov = torch.linalg.inv(fisher)
    cov = 0.5 * (cov + cov.mT)
    return PoseCRB(cov, fisher, cov.diagonal(dim1=-2, dim2=-1).sqrt(), nuis, sigma)
