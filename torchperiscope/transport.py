"""Light transport A(theta) from the hidden scene plane to the wall (paper eqs. 5-7).

``A[b, m, n] = sum_s w[n, s] * D^2 / |p_m - s|^4 * e(s, p_m) * v_b(s, p_m)``: sources ``s`` of patch
``n`` (a :class:`~torchperiscope.geometry.Quadrature`), Lambertian emitter and wall on parallel
planes (cos * cos / r^2 = D^2 / r^4), an optional emitter profile
``e = cos(angle_h)^p_h * cos(angle_v)^p_v`` (angles at the source, in the horizontal and vertical
planes; ``(1, 18)`` is the published LCD model), and the visibility ``v`` of the posed occluder
(:mod:`torchperiscope.visibility`). Rows ``m = iz * W + ix`` (wall row 0 at the top), columns
``n = r * w + c`` (scene column 0 at the largest x). Units: weights in m^2 make ``A f`` the
irradiance (per unit radiance, up to the wall's albedo / pi) of a scene of radiance ``f``.

Two evaluation paths, chosen automatically, agree to ~1e-9 relative:

* **separable** -- when the patch sources form tensor grids and the occluder is a set of
  axis-aligned rectangles in planes of constant y (cards, the D11 card on its bar) posed by a
  translation. ``1 / r^4`` is expanded in a positive exponential sum (``exp(-t dx^2) exp(-t dz^2)``
  per term, trapezoid rule on ``1/x^2 = int exp(2u - e^u x) du``) and each rectangle's shadow is a
  product of an x- and a z-indicator, so A is a short sum of Kronecker products: built by one
  matrix product, and ``render`` applies it without materializing A. For many products with one
  pose, :func:`transport_operator` / :meth:`Transport.operator` keep the factors (compressed to
  the fewest terms) as a :class:`~torchperiscope.operators.KroneckerSum`.
* **general** -- any polygon mesh and pose: the unoccluded transport minus the shadowed part,
  evaluated per patch inside the bounding window of its shadows, chunked to bound memory
  (checkpointed in backward).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache
from itertools import combinations

import numpy as np
import torch
from torch import nn

from ._checks import PeriscopeError, check_batch, check_dtype, check_finite, check_positive, check_shape
from .geometry import Geometry, Quadrature, grid_quadrature
from .occluders import Occluder, check_pose
from .operators import Dense, KroneckerSum, LinearOperator
from .visibility import (
    box_edge_terms,
    box_side,
    check_between,
    edge_coverage,
    edge_index,
    edge_lines,
    project,
    shadow,
    strip_coverage,
    takes_box_kernel,
)

__all__ = [
    "transport_matrix",
    "transport_operator",
    "render",
    "render_adjoint",
    "Transport",
    "expsum_inverse_square",
]

_MAX_ELEMENTS = 1 << 18  # elements per chunk tensor in the general path (cache-sized: faster than larger)
_MAX_FAST_ELEMENTS = 1 << 20  # the box kernel's and hard scanlines': many small steps, larger is faster


@lru_cache(maxsize=32)
def expsum_inverse_square(R: float, tol: float = 1e-10) -> tuple[np.ndarray, np.ndarray]:
    """Rates ``t`` and positive weights ``c`` with ``|sum c exp(-t x) - x^-2| <= tol x^-2`` on [1, R]."""
    R = max(float(R), 1.0 + 1e-6)
    u_lo = 0.5 * math.log(2 * tol / (3 * R * R))
    T = 1.0
    while (1 + T) * math.exp(-T) > tol / 3:
        T += 1.0
    u_hi = math.log(T)
    x = np.geomspace(1.0, R, 2001)
    for h in (1.0, 0.8, 0.6, 0.5, 0.45, 0.4, 0.35, 0.3, 0.25, 0.2, 0.15, 0.1):
        u = np.arange(u_lo, u_hi + h, h)
        t, c = np.exp(u), h * np.exp(2 * u)
        err = np.abs((c[None] * np.exp(-t[None] * x[:, None])).sum(1) * x * x - 1).max()
        if err <= tol:
            return t, c
    raise RuntimeError(f"exponential sum did not reach {tol} on [1, {R}]")  # pragma: no cover


def _check_emitter(emitter) -> tuple[float, float]:
    try:
        ph, pv = (float(e) for e in emitter)
    except (TypeError, ValueError):
        raise PeriscopeError(f"emitter: expected [p_horizontal, p_vertical], got {emitter!r}") from None
    if not (math.isfinite(ph) and math.isfinite(pv) and ph >= 0 and pv >= 0):
        raise PeriscopeError(f"emitter: exponents must be finite and >= 0, got {emitter!r}")
    return ph, pv


def _grid_axes(quad: Quadrature, h: int, w: int):
    """(SX (w, qx), SZ (h, qz), patch weights (N,)) when ``quad`` is a per-patch tensor grid."""
    if quad.grid_shape is None:
        return None
    qz, qx = quad.grid_shape
    P = quad.points.reshape(h, w, qz, qx, 3)
    SX, SZ = P[0, :, 0, :, 0], P[:, 0, :, 0, 2]
    if not (
        torch.equal(P[..., 0], SX[None, :, None, :].expand_as(P[..., 0]))
        and torch.equal(P[..., 2], SZ[:, None, :, None].expand_as(P[..., 2]))
    ):
        return None
    wts = quad.weights
    if not bool((wts == wts[:, :1]).all()):
        return None
    return SX, SZ, wts[:, 0]


@dataclass
class _Setup:
    """Everything pose-independent, in one dtype/device."""

    geometry: Geometry
    quad: Quadrature
    xs: torch.Tensor  # (W,) wall sample x
    zs: torch.Tensor  # (H,) wall sample z
    pixel: tuple[float, float]  # (dz, dx)
    emitter: tuple[float, float]
    axes: tuple | None  # separable quadrature axes
    expsum: tuple[torch.Tensor, torch.Tensor] | None


def _setup(geometry, quadrature, wall, emitter, dtype, device) -> _Setup:
    if not isinstance(geometry, Geometry):
        raise PeriscopeError(f"geometry: expected a Geometry, got {type(geometry).__name__}")
    if isinstance(quadrature, Quadrature):
        quad = quadrature.to(dtype=dtype, device=device)
        check_shape(quad.points, [geometry.N, "S", 3], "quadrature.points")
    else:
        quad = grid_quadrature(geometry.scene, quadrature, dtype, device)
    if wall is None:
        xs, zs = geometry.wall.grid(dtype, device)
        pixel = geometry.wall.pixel_size
    else:
        xs, zs = (torch.as_tensor(t, dtype=dtype, device=device) for t in wall)
        for v, n, name, sign in ((xs, 1, "x", 1), (zs, 0, "z", -1)):
            check_shape(v, [geometry.wall.resolution[n]], f"wall {name} samples")
            check_finite(v, f"wall {name} samples")
            if len(v) < 2 or not bool((sign * v.diff() > 0).all()):
                order = (
                    "increasing (column 0 at the smallest x)" if sign > 0 else "decreasing (row 0 at the top)"
                )
                raise PeriscopeError(
                    f"wall {name} samples: expected at least 2, strictly {order}, got {v.tolist()[:6]}"
                )
        pixel = (
            float((zs[0] - zs[-1]).abs()) / max(len(zs) - 1, 1),
            float((xs[-1] - xs[0]).abs()) / max(len(xs) - 1, 1),
        )
    axes = _grid_axes(quad, *geometry.scene.resolution)
    es = None
    if axes is not None:
        D2 = geometry.depth**2
        dxm = max(
            abs(float(xs.max() - quad.points[..., 0].min())), abs(float(xs.min() - quad.points[..., 0].max()))
        )
        dzm = max(
            abs(float(zs.max() - quad.points[..., 2].min())), abs(float(zs.min() - quad.points[..., 2].max()))
        )
        t, c = expsum_inverse_square(round(1 + (dxm**2 + dzm**2) / D2 + 1e-3, 3))
        es = (torch.as_tensor(t, dtype=dtype, device=device), torch.as_tensor(c, dtype=dtype, device=device))
    return _Setup(geometry, quad, xs, zs, pixel, _check_emitter(emitter), axes, es)


def _posed(occluder: Occluder | None, pose, setup: _Setup, dtype, device):
    if occluder is None:
        return None, None
    if not isinstance(occluder, Occluder):
        raise PeriscopeError(f"occluder: expected an Occluder, got {type(occluder).__name__}")
    if pose is None:
        raise PeriscopeError("pose: required with an occluder, expected shape (B, 3) or (B, 6)")
    pose = check_pose(pose)  # a list: float64 first, then the working dtype
    pose = pose.to(dtype=dtype, device=device)
    V = occluder.vertices(pose)
    check_between(V, setup.geometry.depth)
    return pose, V


def _rectangles(occluder: Occluder, V: torch.Tensor):
    """(y, x0, x1, z0, z1), each (B, F), of posed axis-aligned rectangles."""
    return V[..., 0, 1], V[..., 0].amin(-1), V[..., 0].amax(-1), V[..., 2].amin(-1), V[..., 2].amax(-1)


def _strip(a: torch.Tensor, b: torch.Tensor, mode: str, width: float) -> torch.Tensor:
    """Coverage of the interval ``a >= 0, b >= 0`` between two parallel shadow edges (pixels): the
    hard indicator at the pixel centre, or :func:`~torchperiscope.visibility.strip_coverage` of the
    soft pixel-integrated edges."""
    if mode == "hard":
        return ((a >= 0) & (b >= 0)).to(a.dtype)
    return strip_coverage(edge_coverage(a, width), edge_coverage(b, width))


def _separable_factors(setup: _Setup, occluder, V, mode, width):
    """Factors ``Fz`` (B, L, H, h) and ``Ex`` (B, L, W, w) with ``A[b] = sum_L Fz[b, L] (x) Ex[b, L]``."""
    g = setup.geometry
    D, D2 = g.depth, g.depth**2
    SX, SZ, wn = setup.axes
    t, c = setup.expsum
    ph, pv = setup.emitter
    dx = setup.xs[:, None, None] - SX[None]  # (W, w, qx)
    dz = setup.zs[:, None, None] - SZ[None]  # (H, h, qz)
    phi = torch.exp(-t[:, None, None, None] * (dx * dx / D2)[None])  # (K, W, w, qx)
    psi = (c / D2)[:, None, None, None] * torch.exp(-t[:, None, None, None] * (1 + dz * dz / D2)[None])
    if ph:
        phi = phi * (D2 / (D2 + dx * dx)) ** (ph / 2)
    if pv:
        psi = psi * (D2 / (D2 + dz * dz)) ** (pv / 2)
    h, w = g.scene.resolution
    wrow = wn.reshape(h, w)
    if not bool((wrow == wrow[:1]).all()):  # fold per-column weights into Ex, per-row into Fz
        raise PeriscopeError("quadrature: separable weights must be uniform over scene rows")
    wcol = wrow[0]
    B = 1 if V is None else V.shape[0]
    Fs = [psi.sum(-1)[None].expand(B, -1, -1, -1)]  # (B, K, H, h)
    Es = [(phi.sum(-1) * wcol)[None].expand(B, -1, -1, -1)]  # (B, K, W, w)
    if V is not None:
        ys, x0, x1, z0, z1 = _rectangles(occluder, V)
        m = D / ys  # (B, F) magnification from a source on y = 0
        dzp, dxp = setup.pixel
        # wall x of the shadow edges for every (b, f, c, i): sx (1 - m) + X m, in pixels
        sx = SX[None, None] * (1 - m)[..., None, None]
        sz = SZ[None, None] * (1 - m)[..., None, None]
        ex0 = (sx + (x0 * m)[..., None, None]) / dxp  # (B, F, w, qx)
        ex1 = (sx + (x1 * m)[..., None, None]) / dxp
        ez0 = (sz + (z0 * m)[..., None, None]) / dzp
        ez1 = (sz + (z1 * m)[..., None, None]) / dzp
        u = (setup.xs / dxp)[None, None, :, None, None]  # (1, 1, W, 1, 1)
        v = (setup.zs / dzp)[None, None, :, None, None]
        X = _strip(u - ex0[:, :, None], ex1[:, :, None] - u, mode, width)  # (B, F, W, w, qx)
        Z = _strip(v - ez0[:, :, None], ez1[:, :, None] - v, mode, width)  # (B, F, H, h, qz)
        F = X.shape[1]
        for k in range(1, F + 1):
            for sub in combinations(range(F), k):
                XS, ZS = X[:, sub[0]], Z[:, sub[0]]
                for f in sub[1:]:
                    XS, ZS = XS * X[:, f], ZS * Z[:, f]
                sign = -1.0 if k % 2 else 1.0
                Es.append(sign * torch.einsum("kxci,bxci->bkxc", phi, XS) * wcol)
                Fs.append(torch.einsum("kzrj,bzrj->bkzr", psi, ZS))
    return torch.cat(Fs, 1), torch.cat(Es, 1)


def _free_direct(setup: _Setup) -> torch.Tensor:
    """Unoccluded transport (M, N) summed source by source (any quadrature)."""
    g = setup.geometry
    H, W = g.wall.resolution
    P, wts = setup.quad.points, setup.quad.weights
    out = []
    step = max(1, _MAX_ELEMENTS // (P.shape[1] * H * W))
    for n0 in range(0, P.shape[0], step):
        k = _kernel(setup, P[n0 : n0 + step], setup.xs[None, None, None, :], setup.zs[None, None, :, None])
        out.append((k * wts[n0 : n0 + step, :, None, None]).sum(1).reshape(-1, H * W))
    return torch.cat(out, 0).T


def _kernel(setup: _Setup, S: torch.Tensor, px: torch.Tensor, pz: torch.Tensor) -> torch.Tensor:
    """``D^2 / r^4 * emitter`` for sources S (..., 3) and wall points (px, pz) broadcast after them."""
    D2 = setup.geometry.depth**2
    dx2 = (px - S[..., 0, None, None]) ** 2
    dz2 = (pz - S[..., 2, None, None]) ** 2
    r2 = D2 + dx2 + dz2
    k = D2 / (r2 * r2)
    ph, pv = setup.emitter
    if ph:
        k = k * (D2 / (D2 + dx2)) ** (ph / 2)
    if pv:
        k = k * (D2 / (D2 + dz2)) ** (pv / 2)
    return k


def _shadow_general(
    setup: _Setup, V: torch.Tensor, mode: str, width: float, f=None, axes=None, surfaces=None
) -> torch.Tensor:
    """Shadowed part of the transport, (B, N, H, W): per patch, inside its shadows' window.

    With scenes ``f`` (B, C, N) it returns the shadowed part of the photos, (B, C, H, W), without
    holding the (B, N, H, W) tensor. ``axes``: the occluder's edge axes under a translation pose
    (:func:`_edge_axes`), so that axis-parallel shadow edges are evaluated in 1-D. ``surfaces``:
    ``(occluder, pose)`` whose surface groups, outward normals and antiparallel edge pairs the soft
    shadows use (:class:`~torchperiscope.occluders.Occluder`)."""
    g = setup.geometry
    H, W = g.wall.resolution
    dzp, dxp = setup.pixel
    P, wts = setup.quad.points, setup.quad.weights
    N, S = wts.shape
    B = V.shape[0]
    scale = torch.tensor([1 / dxp, 1 / dzp], dtype=V.dtype, device=V.device)
    x0p, z0p = float(setup.xs[0]) / dxp, float(setup.zs[0]) / dzp  # pixel coords of sample (0, 0)
    sx = 1.0 if float(setup.xs[-1] - setup.xs[0]) >= 0 else -1.0  # index direction along x
    sz = 1.0 if float(setup.zs[-1] - setup.zs[0]) >= 0 else -1.0
    boxed = False  # whether the box kernel covers the occluder's polygons (else logistic strips)
    if mode == "soft" and surfaces is not None:
        occ, sides = surfaces[0], surfaces[0].sides()
        boxed = takes_box_kernel(occ.edge_pairs(), sides, occ.n_faces, V.shape[2])
    # the window's margin: the logistic strips' coverage is < 1e-7 past 16 widths (the tails are
    # dropped); the box kernel's support ends half its side past the shadow (exact)
    pad = 0.0 if mode == "hard" else box_side(width) / 2 + 0.5 if boxed else 0.5 + 16.0 * width
    with torch.no_grad():  # windows: index ranges of each (b, n) patch's shadows, padded for soft tails
        proj = project(V.detach()[:, None, None], P[None, :, :, None], g.depth) * scale
        fi = sx * (proj[..., 0].flatten(2) - x0p)  # (B, N, S*F*K) fractional column index
        fj = sz * (proj[..., 1].flatten(2) - z0p)
        ia = torch.floor(fi.amin(-1) - pad).clamp(0, W - 1).long()
        ib = torch.ceil(fi.amax(-1) + pad).clamp(0, W - 1).long()
        ja = torch.floor(fj.amin(-1) - pad).clamp(0, H - 1).long()
        jb = torch.ceil(fj.amax(-1) + pad).clamp(0, H - 1).long()
        empty = (
            (fi.amax(-1) + pad < 0)
            | (fi.amin(-1) - pad > W - 1)
            | (fj.amax(-1) + pad < 0)
            | (fj.amin(-1) - pad > H - 1)
        )
        Bw, Bh = int((ib - ia + 1).max()), int((jb - ja + 1).max())
    C = 1 if f is None else f.shape[1]
    out = torch.zeros(B * (N if f is None else C) * H * W, dtype=V.dtype, device=V.device)
    per_source, fast = Bh * Bw, boxed or mode == "hard"  # elements per source in a chunk's tensors
    if fast:  # every edge at once over its band (box) or its columns (hard), and the window's sums
        E = sum(surfaces[0].sides()) if surfaces is not None else V.shape[1] * V.shape[2]
        with torch.no_grad():
            ext = (torch.roll(proj, -1, dims=-2) - proj).abs().flatten(0, -2).amax(0) + 2  # (2,) pixels
        if boxed:  # per surface, the window widened by the box
            side, G = box_side(width), occ.n_faces if occ.groups is None else len(set(occ.groups.tolist()))
            per_source = G * (Bh + side) * (Bw + side) + E * int(ext.prod())
        else:
            per_source = (Bh + 1) * Bw + E * int(ext[0])
    chunk = max(1, (_MAX_FAST_ELEMENTS if fast else _MAX_ELEMENTS) // (B * S * per_source))
    ar_h, ar_w = torch.arange(Bh, device=V.device), torch.arange(Bw, device=V.device)
    for n0 in range(0, N, chunk):
        sl = slice(n0, n0 + chunk)
        args = (V, P[sl], wts[sl], ia[:, sl], ja[:, sl], Bh, Bw, mode, width, axes, surfaces, boxed)
        if torch.is_grad_enabled() and V.requires_grad:
            vals = torch.utils.checkpoint.checkpoint(_window_contrib, setup, *args, use_reentrant=False)
        else:
            vals = _window_contrib(setup, *args)
        iz = ja[:, sl, None, None] + ar_h[:, None]
        ix = ia[:, sl, None, None] + ar_w[None, :]
        ok = (iz < H) & (ix < W) & ~empty[:, sl, None, None]
        pix = iz.clamp(max=H - 1) * W + ix.clamp(max=W - 1)  # (B, n, Bh, Bw)
        if f is None:
            bn = torch.arange(B, device=V.device)[:, None] * N + torch.arange(N, device=V.device)[sl][None]
            flat, ok = bn[..., None, None] * (H * W) + pix, ok.expand_as(vals)
        else:  # weight by the scene and sum over the chunk's patches per (b, c)
            vals = vals[:, None] * f[:, :, sl, None, None]  # (B, C, n, Bh, Bw)
            bc = torch.arange(B * C, device=V.device).reshape(B, C)
            flat = bc[:, :, None, None, None] * (H * W) + pix[:, None]
            ok = ok[:, None].expand_as(vals)
        out.index_add_(0, flat.expand_as(vals)[ok], vals[ok])  # in place: a copy per chunk is quadratic in B
    return out.reshape(B, N if f is None else C, H, W)


def _window_contrib(setup, V, P, wts, ia, ja, Bh, Bw, mode, width, axes, surfaces=None, boxed=False):
    """Sum over the sources of each patch of ``w K (1 - v)`` on its window: (B, n, Bh, Bw).
    Hard shadows by :func:`_hard_window_shadow`; soft ones by the box kernel
    (:func:`_box_window_shadow`) when ``boxed``, else by :func:`shadow`'s strips."""
    g = setup.geometry
    H, W = g.wall.resolution
    dzp, dxp = setup.pixel
    scale = torch.tensor([1 / dxp, 1 / dzp], dtype=V.dtype, device=V.device)
    iz = (ja[..., None] + torch.arange(Bh, device=V.device)).clamp(max=H - 1)  # (B, n, Bh)
    ix = (ia[..., None] + torch.arange(Bw, device=V.device)).clamp(max=W - 1)  # (B, n, Bw)
    pz, px = setup.zs[iz], setup.xs[ix]
    proj = project(V[:, None, None], P[None, :, :, None], g.depth) * scale  # (B, n, S, F, K, 2)
    lines, groups, pairs, sides = edge_lines(proj), None, None, None
    if surfaces is not None:
        occluder, pose = surfaces
        facing, groups, pairs = occluder.facing(pose, V, P), occluder.groups, occluder.edge_pairs()
        sides = occluder.sides()
        if facing is not None:
            lines = lines._replace(face_ok=lines.face_ok & facing)
    if boxed:
        sh = _box_window_shadow(
            setup, proj, lines.face_ok, ia, ja, Bh, Bw, box_side(width), groups, sides, axes
        )
    elif mode == "hard":
        sh = _hard_window_shadow(setup, proj, lines.face_ok, ia, ja, Bh, Bw, sides)
    else:
        lines = lines.map(lambda t: t[:, :, :, None, None])  # (B, n, S, 1, 1, F[, K])
        u = (px / dxp)[:, :, None, None, :]  # (B, n, 1, 1, Bw)
        v = (pz / dzp)[:, :, None, :, None]  # (B, n, 1, Bh, 1)
        sh = shadow(lines, u, v, mode, width, axes, groups=groups, pairs=pairs, sides=sides)
    k = _kernel(setup, P[None], px[:, :, None, None, :], pz[:, :, None, :, None])
    return torch.einsum("bnsyx,ns->bnyx", sh * k, wts)


def _window_index(setup, proj, ia, ja, shift: float = 0.0):
    """Projected vertices (B, n, S, F, K, 2) in pixel units -> (column, row) (B, n, S, F, K) each in
    the index coordinates of each patch's window (first column ``ia``, row ``ja``, (B, n)), plus
    ``shift``: pixel (c, r) of the window is at integer (c + shift, r + shift)."""
    dzp, dxp = setup.pixel
    sx = 1.0 if float(setup.xs[-1] - setup.xs[0]) >= 0 else -1.0
    sz = 1.0 if float(setup.zs[-1] - setup.zs[0]) >= 0 else -1.0
    col = sx * (proj[..., 0] - float(setup.xs[0]) / dxp) - ia[:, :, None, None, None] + shift
    row = sz * (proj[..., 1] - float(setup.zs[0]) / dzp) - ja[:, :, None, None, None] + shift
    return col, row


def _hard_window_shadow(setup, proj, face_ok, ia, ja, Bh, Bw, sides=None) -> torch.Tensor:
    """Hard shadows (B, n, S, Bh, Bw), 1 where a pixel centre lies inside a projected convex
    polygon (or on its boundary, but for a right edge or vertex exactly on a column of centres:
    the point-in-polygon test of :func:`~torchperiscope.visibility.shadow`, by scanlines). In each
    window column a polygon covers the rows between its two boundary chains; every edge crosses
    the columns ``[ceil(u_min), ceil(u_max))`` of its u-range (so the edges of a chain tile the
    polygon's columns exactly, shared vertices being the same numbers), and marks +1 at the first
    row at or past its crossing on the near chain, -1 at the first row past it on the far one; the
    marks of all polygons are summed down the columns, and covered is where the count is positive.
    The cost is each edge's column span per source, not (edges x window). ``proj``, ``face_ok``,
    ``ia``, ``ja`` as :func:`_box_window_shadow`; ``sides``: the polygons' vertex counts (padding
    edges skipped)."""
    B, n, S, F, K = proj.shape[:5]
    dev, dt = proj.device, proj.dtype
    col, row = _window_index(setup, proj, ia, ja)
    lines = edge_lines(torch.stack([col, row], -1))
    fe, ke, ke1 = edge_index(F, K, sides, device=dev)
    ca, ra, cb, rb = col[..., fe, ke], row[..., fe, ke], col[..., fe, ke1], row[..., fe, ke1]  # (B, n, S, E)
    with torch.no_grad():
        c0 = torch.ceil(torch.minimum(ca, cb)).clamp(-1, Bw)
        c1 = torch.ceil(torch.maximum(ca, cb)).clamp(-1, Bw)  # exclusive
        Wb = max(1, int((c1 - c0).max()))
    cc = c0[..., None] + torch.arange(Wb, dtype=dt, device=dev)  # (B, n, S, E, Wb)
    du = cb - ca
    t = (cc - ca[..., None]) / torch.where(du != 0, du, torch.ones_like(du))[..., None]
    r = ra[..., None] + (rb - ra)[..., None] * t  # each edge's row on each column it crosses
    near = ((lines.orient[..., fe] * du) > 0)[..., None]  # the chain of smaller rows: +1 at ceil(r)
    at = torch.where(near, torch.ceil(r), torch.floor(r) + 1).clamp(0, Bh)
    ok = (cc < c1[..., None]) & (cc >= 0) & (cc < Bw) & (face_ok & lines.face_ok)[..., fe, None]
    sign = torch.where(near, 1.0, -1.0).to(dt) * ok
    idx = (at.long() * Bw + cc.long().clamp(0, Bw - 1)).flatten(3)
    count = torch.zeros(B, n, S, (Bh + 1) * Bw, dtype=dt, device=dev)
    count = count.scatter_add(-1, idx, sign.flatten(3))
    return (count.reshape(B, n, S, Bh + 1, Bw)[..., :Bh, :].cumsum(-2) > 0.5).to(dt)


def _box_window_shadow(setup, proj, face_ok, ia, ja, Bh, Bw, side: int, groups, sides, axes) -> torch.Tensor:
    """The box kernel's shadowed fraction (B, n, S, Bh, Bw) on each patch's window, band-limited.

    A box of ``side`` whole pixels is the union of ``side x side`` unit cells (centred on pixel
    centres for an odd side, on pixel corners for an even one), so each surface's coverage is the
    mean over those cells of its exact one-pixel coverage: that is evaluated once on a window
    widened by ``side - 1`` (shifted by half a pixel for an even side) and box-filtered, so the
    cost of a wide kernel is about that of a one-pixel one. The one-pixel coverage is the
    Green's-theorem sum of :func:`~torchperiscope.visibility.box_polygon_coverage`, each edge's term
    evaluated only where it varies: in window index coordinates (column c, row r) it is 0 outside
    the columns its x-range reaches (plus half a pixel), its clipped width ``L(c)`` in every row
    wholly on the inside of it, and the full expression only in the band of rows its y-range
    reaches; the band is evaluated and scattered, and ``L`` is scattered once at the rows where it
    starts and stops and summed down the columns. ``proj`` (B, n, S, F, K, 2) projected vertices
    in pixel units, ``face_ok`` (B, n, S, F) (facing folded in), ``ia``, ``ja`` (B, n) the windows'
    first column and row; ``axes`` (:func:`_edge_axes`, or None): edges vertical on the wall
    (``"u"``) add nothing (no x-range) and are skipped."""
    B, n, S, F, K = proj.shape[:5]
    dev = proj.device
    Bh, Bw = Bh + side - 1, Bw + side - 1  # the widened window of unit cells
    col, row = _window_index(setup, proj, ia, ja, (side - 1) / 2)
    lines = edge_lines(torch.stack([col, row], -1))  # orientation in index coordinates
    vertical = None if axes is None else (lambda f, k: axes[f][k] == "u")
    fe, ke, ke1 = edge_index(F, K, sides, vertical, dev)
    ca, ra = col[..., fe, ke], row[..., fe, ke]  # (B, n, S, E): each edge's ends
    cb, rb = col[..., fe, ke1], row[..., fe, ke1]
    ok = (face_ok & lines.face_ok).to(proj.dtype)
    weight = (-lines.orient * ok)[..., fe]  # (B, n, S, E)
    surface = list(range(F)) if groups is None else [int(g) for g in groups]
    gid = sorted(set(surface))
    ge = torch.tensor([gid.index(surface[f]) for f in fe.tolist()], device=dev)
    G, h = len(gid), 0.5
    with torch.no_grad():  # the bands: index ranges (exact supports, clamped to the window)
        c0 = torch.ceil(torch.minimum(ca, cb) - h).clamp(0, Bw).long()
        c1 = torch.floor(torch.maximum(ca, cb) + h).clamp(-1, Bw - 1).long()
        r0 = torch.ceil(torch.minimum(ra, rb) - h).clamp(0, Bh).long()  # rows before: wholly inside
        r1 = torch.floor(torch.maximum(ra, rb) + h).clamp(-1, Bh - 1).long()
        Wb = max(1, int((c1 - c0 + 1).max()))
        Hb = max(1, int((r1 - r0 + 1).max()))
    cc = c0[..., None] + torch.arange(Wb, device=dev)  # (B, n, S, E, Wb)
    rr = r0[..., None] + torch.arange(Hb, device=dev)  # (B, n, S, E, Hb)
    cc_ok, rr_ok = cc <= c1[..., None], rr <= r1[..., None]
    e4 = [t[..., None, None] for t in (ca, ra, cb, rb)]
    band = box_edge_terms(*e4, cc[..., None, :].to(proj.dtype), rr[..., :, None].to(proj.dtype), 1)
    band = band * (weight[..., None, None] * (rr_ok[..., :, None] & cc_ok[..., None, :]))
    stride = (Bh + 1) * (Bw + 1)  # a dummy row and column take what falls outside
    cc_i = torch.where(cc_ok, cc, Bw)
    rr_i = torch.where(rr_ok, rr, Bh)
    at = ge[..., None, None] * stride + rr_i[..., :, None] * (Bw + 1) + cc_i[..., None, :]
    total = torch.zeros(B, n, S, G * stride, dtype=proj.dtype, device=dev)
    total = total.scatter_add(-1, at.flatten(3), band.flatten(3))
    # rows wholly inside the edge (before its band): its clipped width, summed down the columns
    lo = torch.minimum(ca, cb)[..., None]
    hi = torch.maximum(ca, cb)[..., None]
    ccf = cc.to(proj.dtype)
    L = (torch.minimum(hi, ccf + h) - torch.maximum(lo, ccf - h)).clamp(min=0)
    L = L * (torch.sign(cb - ca) * weight)[..., None] * cc_ok  # (B, n, S, E, Wb)
    start = ge[..., None] * stride + cc_i  # row 0
    stop = ge[..., None] * stride + r0[..., None] * (Bw + 1) + cc_i  # row r0 (Bh: the dummy row)
    steps = torch.zeros(B, n, S, G * stride, dtype=proj.dtype, device=dev)
    steps = steps.scatter_add(-1, torch.cat([start, stop], -1).flatten(3), torch.cat([L, -L], -1).flatten(3))
    steps = steps.reshape(B, n, S, G, Bh + 1, Bw + 1).cumsum(-2)
    cover = (total.reshape(B, n, S, G, Bh + 1, Bw + 1) + steps)[..., :Bh, :Bw].clamp(0, 1)
    if side > 1:  # the mean over each box's unit cells (separable running sums)
        cover = _running_mean(_running_mean(cover, side, -1), side, -2)
    one_minus = 1 - torch.finfo(proj.dtype).eps * 4
    return -torch.expm1(torch.log1p(-cover.clamp(max=one_minus)).sum(3))


def _running_mean(x: torch.Tensor, k: int, dim: int) -> torch.Tensor:
    """Means of ``k`` consecutive entries along ``dim`` (its length shrinks by ``k - 1``)."""
    c = torch.nn.functional.pad(x.cumsum(dim), (0, 0) * (-1 - dim) + (1, 0))
    n = c.shape[dim]
    return (c.narrow(dim, k, n - k) - c.narrow(dim, 0, n - k)) / k


def _check_mode(visibility: str, width: float):
    if visibility not in ("hard", "soft"):
        raise PeriscopeError(f"visibility: expected 'hard' or 'soft', got {visibility!r}")
    return check_positive(width, "width")


def _dtype_of(x, dtype, name="pose"):
    """``dtype`` when given, else ``x``'s floating dtype, else the default; float32 or float64."""
    if dtype is not None:
        return check_dtype(dtype, "dtype")
    if isinstance(x, torch.Tensor) and (x.is_floating_point() or x.is_complex()):
        return check_dtype(x.dtype, name)
    return check_dtype(torch.get_default_dtype(), "torch.get_default_dtype()")


def _device_of(pose, device):
    """``device`` when given, else ``pose``'s, else the CPU; never the meta device (no values)."""
    out = torch.device(device) if device is not None else None
    if out is None:
        out = pose.device if isinstance(pose, torch.Tensor) else torch.device("cpu")
    if out.type == "meta":
        raise PeriscopeError(
            f"{'device' if device is not None else 'pose'}: a tensor on the meta device holds no values "
            "to compute with; expected one on the CPU or a GPU"
        )
    return out


def transport_matrix(
    geometry: Geometry,
    occluder: Occluder | None,
    pose: torch.Tensor | None,
    *,
    quadrature: int | tuple[int, int] | Quadrature = 4,
    wall: tuple[torch.Tensor, torch.Tensor] | None = None,
    visibility: str = "hard",
    width: float = 1.0,
    emitter=(0.0, 0.0),
    dtype: torch.dtype | None = None,
    device=None,
) -> torch.Tensor:
    """The transport matrix A(theta), shape (B, M, N) (B = 1 without an occluder).

    Args:
        geometry: scene plane and wall (their resolutions set N = h w and M = H W).
        occluder: an :class:`Occluder` or None for the unoccluded transport.
        pose: (B, 3) translations (or (B, 6) with axis-angle) of the occluder's reference point, m.
        quadrature: sources per axis per patch (midpoint rule) or an explicit :class:`Quadrature`.
        wall: optional explicit wall samples ``(xs (W,), zs (H,))`` replacing the pixel centres.
        visibility: ``'hard'`` or ``'soft'`` (differentiable in ``pose``); ``width`` in wall pixels.
        emitter: cos exponents (horizontal, vertical) of the emitter profile; (0, 0) = Lambertian.
        dtype, device: default to the pose's (or torch's default dtype, CPU).

    Example:
        >>> from torchperiscope.geometry import Geometry, ScenePlane, Wall
        >>> from torchperiscope.occluders import card
        >>> g = Geometry(ScenePlane((0.02, 0.43), (0.14, 0.44), (9, 11)),
        ...              Wall(1.03, (0.52, 0.96), (0.05, 0.49), (13, 15)))
        >>> transport_matrix(g, card(0.05), torch.tensor([[0.52, 0.57, 0.30]])).shape
        torch.Size([1, 195, 99])
    """
    width = _check_mode(visibility, width)
    dtype, device = _dtype_of(pose, dtype), _device_of(pose, device)
    setup = _setup(geometry, quadrature, wall, emitter, dtype, device)
    pose, V = _posed(occluder, pose, setup, dtype, device)
    return _matrix(setup, occluder, pose, V, visibility, width)


def _separable(setup: _Setup, occluder, pose) -> bool:
    return setup.axes is not None and (
        occluder is None
        or (pose.shape[1] == 3 and occluder.n_faces <= 4 and occluder.is_axis_aligned_rectangles())
    )


def _edge_axes(occluder: Occluder, pose: torch.Tensor):
    """:meth:`Occluder.edge_axes` for translation poses (B, 3); None (every edge general) with a
    rotation, whose gradient also moves the edges' directions."""
    return occluder.edge_axes() if pose.shape[1] == 3 else None


def _kronecker_blocks(Fz: torch.Tensor, Ex: torch.Tensor) -> torch.Tensor:
    """``sum_L Fz[b, L] (x) Ex[b, L]`` (B, H W, h w) of factors (B, L, H, h), (B, L, W, w), built in
    blocks of wall rows (the transposed temporary stays ~1/8 of A)."""
    B, L, H, h = Fz.shape
    W, w = Ex.shape[-2:]
    A = torch.empty(B, H, W, h, w, dtype=Fz.dtype, device=Fz.device)
    Fp, E = Fz.permute(0, 2, 3, 1), Ex.reshape(B, L, W * w)
    step = max(1, H // 8)
    for i0 in range(0, H, step):
        blk = torch.bmm(Fp[:, i0 : i0 + step].reshape(B, -1, L), E).reshape(B, -1, h, W, w)
        A[:, i0 : i0 + step] = blk.permute(0, 1, 3, 2, 4)
    return A.reshape(B, H * W, h * w)


class _KroneckerMatrix(torch.autograd.Function):
    """A = max(0, sum_L Fz[b, L] (x) Ex[b, L]) (B, H W, h w) with a blocked backward and a
    forward-mode rule. Autograd of the blocked build would copy the whole gradient of A once per
    block (its in-place slice writes): 40 % of a 48^2 x 63^2 refinement step's backward. Entries
    clamped to 0 (the signed sum's rounding where a pixel is fully shadowed) pass no gradient."""

    @staticmethod
    def forward(Fz, Ex):
        return _kronecker_blocks(Fz, Ex).clamp_min_(0)

    @staticmethod
    def setup_context(ctx, inputs, output):
        ctx.zero = output == 0
        ctx.save_for_backward(*inputs)
        ctx.save_for_forward(*inputs)

    @staticmethod
    def backward(ctx, dA):
        Fz, Ex = ctx.saved_tensors
        B, L, H, h = Fz.shape
        W, w = Ex.shape[-2:]
        dA = dA.masked_fill(ctx.zero, 0).reshape(B, H, W, h, w)
        Fp, E = Fz.permute(0, 2, 3, 1), Ex.reshape(B, L, W * w)
        dFp = torch.empty(B, H, h, L, dtype=Fz.dtype, device=Fz.device)
        dE = torch.zeros(B, L, W * w, dtype=Fz.dtype, device=Fz.device)
        step = max(1, H // 8)
        for i0 in range(0, H, step):
            blk = dA[:, i0 : i0 + step].permute(0, 1, 3, 2, 4).reshape(B, -1, W * w)  # (B, rows h, W w)
            dFp[:, i0 : i0 + step] = (blk @ E.mT).reshape(B, -1, h, L)
            dE += Fp[:, i0 : i0 + step].reshape(B, -1, L).mT @ blk
        return dFp.permute(0, 3, 1, 2), dE.reshape(B, L, W, w)

    @staticmethod
    def jvp(ctx, dFz, dEx):
        Fz, Ex = ctx.saved_tensors
        dFz = torch.zeros_like(Fz) if dFz is None else dFz
        dEx = torch.zeros_like(Ex) if dEx is None else dEx
        return _kronecker_blocks(torch.cat([dFz, Fz], 1), torch.cat([Ex, dEx], 1)).masked_fill_(ctx.zero, 0)


def _matrix(setup, occluder, pose, V, mode, width) -> torch.Tensor:
    g = setup.geometry
    H, W = g.wall.resolution
    h, w = g.scene.resolution
    if _separable(setup, occluder, pose):
        return _KroneckerMatrix.apply(*_separable_factors(setup, occluder, V, mode, width))
    free = _free(setup)
    if V is None:
        return free[None]
    sh = _shadow_general(setup, V, mode, width, axes=_edge_axes(occluder, pose), surfaces=(occluder, pose))
    return (free[None] - sh.reshape(V.shape[0], g.N, H * W).transpose(1, 2)).clamp_min(0)


def _operator(setup, occluder, pose, V, mode, width, rtol) -> LinearOperator:
    """A(theta) as an operator: the separable factors (compressed unless they carry autograd), or
    the dense matrix."""
    g = setup.geometry
    if not _separable(setup, occluder, pose):
        A = _matrix(setup, occluder, pose, V, mode, width)
        return Dense(A[0] if A.shape[0] == 1 else A, g.wall.resolution, g.scene.resolution)
    if rtol is not None and not (math.isfinite(float(rtol)) and float(rtol) >= 0):
        raise PeriscopeError(f"rtol: expected a finite number >= 0 or None, got {rtol!r}")
    op = KroneckerSum(*_separable_factors(setup, occluder, V, mode, width))
    needs_grad = torch.is_grad_enabled() and (op.Fz.requires_grad or op.Ex.requires_grad)
    return op if needs_grad or rtol == 0 else op.compress(rtol)


def _free(setup: _Setup) -> torch.Tensor:
    if setup.axes is not None:
        Fz, Ex = _separable_factors(setup, None, None, "hard", 1.0)
        H, W = setup.geometry.wall.resolution
        h, w = setup.geometry.scene.resolution
        A = torch.einsum("lar,lxc->axrc", Fz[0], Ex[0])
        return A.reshape(H * W, h * w)
    return _free_direct(setup)


def transport_operator(
    geometry: Geometry,
    occluder: Occluder | None,
    pose: torch.Tensor | None,
    *,
    quadrature: int | tuple[int, int] | Quadrature = 4,
    wall: tuple[torch.Tensor, torch.Tensor] | None = None,
    visibility: str = "hard",
    width: float = 1.0,
    emitter=(0.0, 0.0),
    dtype: torch.dtype | None = None,
    device=None,
    rtol: float | None = None,
) -> LinearOperator:
    """A(theta) for fixed poses as a :class:`~torchperiscope.operators.LinearOperator`, scenes
    (B, C, h, w) -> photos (B, C, H, W), for the many products of an iterative solver.

    On the separable path (see the module docs) a
    :class:`~torchperiscope.operators.KroneckerSum` of the factors, built once: one product costs
    ``L (h w W + H h W)`` multiply-adds instead of ``H W h w``. Without autograd the factors are
    compressed to the fewest terms whose relative Frobenius error is at most ``rtol`` (default:
    the rounding level ``sqrt(L) eps`` of the dtype, i.e. exact to working precision; ``0``: keep
    all ``L``; see :meth:`~torchperiscope.operators.KroneckerSum.compress`) -- for the card in the
    D11 geometry (126^2 wall, 50^2 scene, 4 x 4 sources) 6 terms instead of 108 in float32.
    When the pose requires grad (and grad mode is on), the factors are kept uncompressed and
    gradients flow to the pose through them. Unlike :func:`transport_matrix` the entries are not
    clamped at 0 (the exponential sum's rounding leaves entries of about ``-1e-9 max |A|``).
    On the general path: :class:`~torchperiscope.operators.Dense` of :func:`transport_matrix`.
    Batch shape ``()`` for one pose, ``(B, 1)`` for B poses (one per photo). Other arguments as
    :func:`transport_matrix`.

    Example:
        >>> from torchperiscope.geometry import Geometry, ScenePlane, Wall
        >>> from torchperiscope.occluders import card
        >>> g = Geometry(ScenePlane((0.02, 0.43), (0.14, 0.44), (9, 11)),
        ...              Wall(1.03, (0.52, 0.96), (0.05, 0.49), (13, 15)))
        >>> pose = torch.tensor([[0.52, 0.57, 0.30]], dtype=torch.float64)
        >>> op = transport_operator(g, card(0.05), pose)
        >>> type(op).__name__, op.in_shape, op.out_shape
        ('KroneckerSum', (9, 11), (13, 15))
        >>> A = transport_matrix(g, card(0.05), pose)[0]
        >>> x = torch.rand(2, 3, 9, 11, dtype=torch.float64)
        >>> bool(torch.allclose(op.apply(x).flatten(-2), x.flatten(-2) @ A.T, rtol=1e-9))
        True
    """
    width = _check_mode(visibility, width)
    dtype, device = _dtype_of(pose, dtype), _device_of(pose, device)
    setup = _setup(geometry, quadrature, wall, emitter, dtype, device)
    pose, V = _posed(occluder, pose, setup, dtype, device)
    return _operator(setup, occluder, pose, V, visibility, width, rtol)


def _scene_pose(scene, pose, name="scene"):
    b = check_shape(scene, ["B", "C", "h", "w"], name)
    if pose is not None:
        check_batch(pose, b["B"], "pose", f" (the {name} batch)")
    return b


def _apply(setup, occluder, pose, V, mode, width, x, adjoint: bool):
    """y = A x (x: (B, C, h, w)) or x = A^T y (y: (B, C, H, W)) for the posed occluder."""
    g = setup.geometry
    if _separable(setup, occluder, pose):
        op = KroneckerSum(*_separable_factors(setup, occluder, V, mode, width))
        return op.adjoint(x) if adjoint else op.apply(x)
    H, W = g.wall.resolution
    h, w = g.scene.resolution
    if adjoint:  # the general path's adjoint goes through the matrix
        A = _matrix(setup, occluder, pose, V, mode, width)
        return torch.matmul(x.flatten(-2), A).reshape(x.shape[0], x.shape[1], h, w)
    if setup.axes is not None:
        free = _apply(setup, None, None, None, mode, width, x, False)
    else:
        free = torch.matmul(x.flatten(-2), _free_direct(setup).T).reshape(x.shape[0], x.shape[1], H, W)
    if V is None:
        return free
    f = x.flatten(-2)
    Vb = V.expand(x.shape[0], -1, -1, -1) if V.shape[0] != x.shape[0] else V
    return free - _shadow_general(setup, Vb, mode, width, f, _edge_axes(occluder, pose), (occluder, pose))


def render(
    scene: torch.Tensor,
    geometry: Geometry,
    occluder: Occluder | None,
    pose: torch.Tensor | None,
    **kwargs,
) -> torch.Tensor:
    """The wall image ``A(theta) f`` of scenes (B, C, h, w) -> (B, C, H, W), without materializing
    A on the separable path. Keyword arguments as :func:`transport_matrix`; pose batch 1 or B."""
    return _render(scene, geometry, occluder, pose, adjoint=False, **kwargs)


def render_adjoint(photo: torch.Tensor, geometry: Geometry, occluder, pose, **kwargs) -> torch.Tensor:
    """The adjoint ``A(theta)^T y`` of :func:`render`: photos (B, C, H, W) -> (B, C, h, w)."""
    return _render(photo, geometry, occluder, pose, adjoint=True, **kwargs)


def _render(
    x,
    geometry,
    occluder,
    pose,
    *,
    adjoint,
    quadrature=4,
    wall=None,
    visibility="hard",
    width=1.0,
    emitter=(0.0, 0.0),
    dtype=None,
    device=None,
):
    name = "photo" if adjoint else "scene"
    shape = ["B", "C", *geometry.wall.resolution] if adjoint else ["B", "C", *geometry.scene.resolution]
    check_shape(x, shape, name)
    check_finite(x, name)
    width = _check_mode(visibility, width)
    dtype = _dtype_of(x, dtype, name)
    device = device or x.device
    setup = _setup(geometry, quadrature, wall, emitter, dtype, device)
    pose, V = _posed(occluder, pose, setup, dtype, device)
    _scene_pose(x, pose, name)
    return _apply(setup, occluder, pose, V, visibility, width, x.to(dtype), adjoint)


class Transport(nn.Module):
    """Transport model with fixed geometry, occluder shape and settings; the pose is an input.

    ``T.matrix(pose)`` -> (B, M, N); ``T.operator(pose)`` -> a linear operator (factors kept);
    ``T(scene, pose)`` -> photos; ``T.adjoint(photo, pose)``.
    Pose-independent quantities (sources, wall samples, exponential sum) are built once, in the
    module's ``dtype`` and device; inputs are converted to them, and ``.to()``, ``.double()``,
    ``.cuda()`` rebuild them (the module has no parameters).
    """

    def __init__(
        self,
        geometry: Geometry,
        occluder: Occluder | None,
        *,
        quadrature=4,
        wall=None,
        visibility: str = "hard",
        width: float = 1.0,
        emitter=(0.0, 0.0),
        dtype=torch.float32,
        device=None,
    ):
        super().__init__()
        self.geometry, self.occluder = geometry, occluder
        self.visibility, self.width = visibility, _check_mode(visibility, width)
        self.dtype = _dtype_of(None, dtype)
        self._settings = (quadrature, wall, emitter)
        self._setup = _setup(geometry, *self._settings, self.dtype, torch.device(device or "cpu"))

    def _apply(self, fn, recurse=True):
        """Follow ``.to()``, ``.double()``, ``.cuda()``: rebuild the setup in the new dtype / device."""
        probe = fn(torch.zeros((), dtype=self.dtype, device=self._setup.xs.device))
        if (probe.dtype, probe.device) != (self.dtype, self._setup.xs.device):
            self.dtype = _dtype_of(None, probe.dtype)
            self._setup = _setup(self.geometry, *self._settings, self.dtype, probe.device)
        return super()._apply(fn, recurse)

    def extra_repr(self) -> str:
        g = self.geometry
        q = self._setup.quad
        return (
            f"wall={g.wall.resolution}, scene={g.scene.resolution}, sources/patch={q.points.shape[1]}, "
            f"occluder={getattr(self.occluder, 'name', None)}, visibility={self.visibility}, "
            f"width={self.width}, emitter={self._setup.emitter}, dtype={self.dtype}"
        )

    def _pose(self, pose):
        return _posed(self.occluder, pose, self._setup, self.dtype, self._setup.xs.device)

    def _width(self, mode, width):
        return _check_mode(mode, self.width if width is None else width)

    def matrix(self, pose=None, *, visibility=None, width=None) -> torch.Tensor:
        pose, V = self._pose(pose)
        mode = visibility or self.visibility
        return _matrix(self._setup, self.occluder, pose, V, mode, self._width(mode, width))

    def operator(self, pose=None, *, visibility=None, width=None, rtol=None) -> LinearOperator:
        """A(theta) at fixed poses as a linear operator (see :func:`transport_operator`)."""
        pose, V = self._pose(pose)
        mode = visibility or self.visibility
        return _operator(self._setup, self.occluder, pose, V, mode, self._width(mode, width), rtol)

    def forward(self, scene: torch.Tensor, pose=None) -> torch.Tensor:
        pose, V = self._pose(pose)
        _scene_pose(scene, pose)
        check_shape(scene, ["B", "C", *self.geometry.scene.resolution], "scene")
        check_finite(scene, "scene")
        return _apply(
            self._setup, self.occluder, pose, V, self.visibility, self.width, scene.to(self.dtype), False
        )

    def adjoint(self, photo: torch.Tensor, pose=None) -> torch.Tensor:
        pose, V = self._pose(pose)
        _scene_pose(photo, pose, "photo")
        check_shape(photo, ["B", "C", *self.geometry.wall.resolution], "photo")
        check_finite(photo, "photo")
        return _apply(
            self._setup, self.occluder, pose, V, self.visibility, self.width, photo.to(self.dtype), True
        )
