"""Shadows of occluder polygons on the wall, hard or soft (differentiable in the vertices).

A point source ``s`` on the scene plane (y = 0) and a polygon with vertices strictly between the
scene plane and the wall (0 < y < D) cast the polygon's central projection onto the wall y = D.
Distances on the wall are measured in *wall pixels* (x scaled by 1/pixel width, z by 1/pixel
height), so a soft width means the same on every axis.

* hard: a wall point is shadowed when it lies inside (or on the boundary of) a projected polygon.
* soft: the shadow as a camera pixel records it. Each edge is a logistic step of scale ``width``
  (pixels; lens blur, penumbra of a finite source) integrated over the pixel's one-pixel footprint
  across the edge (:func:`edge_coverage`); a polygon covers ``p = prod_edges coverage(-d_e)``
  (``d_e`` the signed distance to the edge's line, positive outside), a pair of antiparallel edges
  counting as one strip factor ``c_i + c_j - 1`` (``shadow``'s ``pairs``), and visibility is the union
  over polygons, ``v = exp(sum_f log1p(-p_f))``. As ``width -> 0`` an axis-aligned edge tends to the
  exact pixel-area coverage ``clamp(1/2 - d, 0, 1)`` (the box integral is exact for axis-aligned
  edges and a one-pixel approximation for oblique ones). Degenerate projections (a source in a
  polygon's plane, coincident projected vertices) and zero-length edges are skipped, so values and
  gradients stay finite.
"""

from __future__ import annotations

import torch

from ._checks import PeriscopeError, check_finite, check_positive, check_shape

__all__ = [
    "project",
    "edge_lines",
    "edge_coverage",
    "strip_coverage",
    "shadow",
    "visibility",
    "check_between",
]


def check_between(vertices: torch.Tensor, depth: float, name: str = "occluder") -> None:
    """Raise unless every vertex is finite with 0 < y < depth (between the scene plane and the wall)."""
    if not bool(torch.isfinite(vertices).all()):
        raise PeriscopeError(f"{name}: posed vertices are not finite (pose rotation too large?)")
    y = vertices[..., 1]
    if bool((y <= 0).any()) or bool((y >= depth).any()):
        lo, hi = float(y.detach().min()), float(y.detach().max())
        where = "behind the wall" if hi >= depth else "in front of the scene plane"
        raise PeriscopeError(
            f"{name}: vertices must lie between the scene plane (y = 0) and the wall (y = {depth:g}); "
            f"got y in [{lo:.4g}, {hi:.4g}] ({where})"
        )


def project(vertices: torch.Tensor, sources: torch.Tensor, depth: float) -> torch.Tensor:
    """Central projection onto the wall: vertices (..., V, 3), sources (..., 3) broadcastable over
    the leading dims, both world metres, each source farther from the wall than the vertices
    (y_source < y_vertex; the scene's sources lie on y = 0) -> wall (x, z) of shape (..., V, 2)."""
    s = sources[..., None, :]
    t = (depth - s[..., 1]) / (vertices[..., 1] - s[..., 1])  # (..., V); ordering checked by callers
    x = s[..., 0] + (vertices[..., 0] - s[..., 0]) * t
    z = s[..., 2] + (vertices[..., 2] - s[..., 2]) * t
    return torch.stack([x, z], dim=-1)


def edge_lines(proj: torch.Tensor, eps: float = 1e-9):
    """Edge lines of projected convex polygons, in pixel units.

    Args:
        proj: (..., F, K, 2) projected vertices in pixel units (x / dx, z / dz). Padded polygons
            repeat their last vertex, which gives zero-length edges: they are flagged, not used.
    Returns:
        ``(alpha, beta, gamma, edge_ok, face_ok)``: ``d = alpha * u + beta * v + gamma`` is the
        signed distance (pixels, positive outside) of point (u, v) to each edge; shapes (..., F, K);
        ``face_ok`` (..., F) is False for projections of (near) zero area.
    """
    a = proj
    b = torch.roll(proj, -1, dims=-2)
    e = b - a
    len2 = (e * e).sum(-1)
    edge_ok = len2 > eps * eps
    inv_len = torch.rsqrt(torch.where(edge_ok, len2, torch.ones_like(len2)))
    area2 = (a[..., 0] * b[..., 1] - b[..., 0] * a[..., 1]).sum(-1)  # twice the signed area
    face_ok = area2.abs() > eps
    orient = torch.where(area2 >= 0, torch.ones_like(area2), -torch.ones_like(area2))[..., None]
    alpha = orient * e[..., 1] * inv_len
    beta = -orient * e[..., 0] * inv_len
    gamma = -(alpha * a[..., 0] + beta * a[..., 1])
    return alpha, beta, gamma, edge_ok, face_ok


def edge_coverage(s: torch.Tensor, width: float) -> torch.Tensor:
    """Fraction of a one-pixel box covered by a logistic edge of scale ``width`` (pixels, > 0) whose
    inside starts ``s`` pixels before the box centre (``s > 0``: the centre is inside):
    ``int_{-1/2}^{1/2} sigmoid((s + t) / width) dt``, smooth, in [0, 1], ``c(s) + c(-s) = 1``;
    ``width -> 0`` gives ``clamp(s + 1/2, 0, 1)``. Evaluated on the outer side only (no cancellation)."""
    tau = check_positive(width, "width")

    def outer(t):  # t <= 0
        sp = torch.nn.functional.softplus
        return tau * (sp((t + 0.5) / tau) - sp((t - 0.5) / tau))

    a = -s.abs()
    c = outer(a)
    return torch.where(s < 0, c, 1 - c)


def strip_coverage(c_i: torch.Tensor, c_j: torch.Tensor) -> torch.Tensor:
    """Soft coverage of the strip between two antiparallel edges from their coverages
    (:func:`edge_coverage`): ``max(c_i + c_j - 1, 0)``, exact for parallel edges (a sub-pixel strip
    covers its width), where the product ``c_i c_j`` gives at least 1/4."""
    return (c_i + c_j - 1).clamp(min=0)


def shadow(
    lines,
    u: torch.Tensor,
    v: torch.Tensor,
    mode: str = "hard",
    width: float = 1.0,
    axes=None,
    groups=None,
    pairs=None,
) -> torch.Tensor:
    """Shadowed fraction ``1 - visibility`` at pixel-unit points (u, v).

    ``lines`` from :func:`edge_lines` with shapes (..., F, K); ``u`` and ``v`` broadcast against
    ``(..., P)`` where P indexes points (e.g. (..., 1, Wb) and (..., Hb, 1) for a window; then the
    leading dims of ``lines`` must be padded with singleton point dims by the caller).
    ``axes`` (optional, F x K codes): ``"u"`` for an edge whose line is vertical on the wall for
    every source (``beta == 0`` exactly, so ``d`` depends on ``u`` only), ``"v"`` for a horizontal
    one (``alpha == 0``), None otherwise (:meth:`~torchperiscope.occluders.Occluder.edge_axes`).
    Such an edge is evaluated on the shape of ``u`` (``v``) alone and the face's coverage is the
    product of its u-, v- and other factors, so an axis-aligned rectangle's shadow costs one
    product per point: the same values (the product reordered) and gradients (``d alpha`` resp.
    ``d beta`` are 0 for such an edge) as without ``axes``.
    ``groups`` (optional, F surface ids, :class:`~torchperiscope.occluders.Occluder`): in soft mode
    the coverages of one surface's polygons add (clamped at 1) and surfaces combine as independent
    shadows, ``v = prod_g (1 - min(1, sum_{f in g} p_f))``; without, every polygon is its own.
    ``pairs`` (optional, F x K partner indices, :meth:`~torchperiscope.occluders.Occluder.edge_pairs`):
    antiparallel edges ``i, j`` of a polygon bound a strip whose soft coverage is
    ``max(c_i + c_j - 1, 0)`` (exact for parallel shadow edges: the strip's own coverage, so a
    sub-pixel bar shadows its area, where the product gives at least 1/4 per pixel); without, every
    edge is its own factor. Hard mode is unchanged by it.
    Returns a tensor of the broadcast point shape, in [0, 1].
    """
    alpha, beta, gamma, edge_ok, face_ok = lines
    F, K = alpha.shape[-2], alpha.shape[-1]
    if mode not in ("hard", "soft"):
        raise PeriscopeError(f"visibility: expected mode 'hard' or 'soft', got {mode!r}")
    hard = mode == "hard"
    if not hard:
        width = check_positive(width, "width")
        one_minus = 1 - torch.finfo(alpha.dtype).eps * 4

    def edge(f, k, axis):  # hard: inside the edge's half-plane (or a skipped edge); soft: its coverage
        a, b, c, ok = alpha[..., f, k], beta[..., f, k], gamma[..., f, k], edge_ok[..., f, k]
        d = a * u + c if axis == "u" else b * v + c if axis == "v" else a * u + b * v + c
        if hard:
            return (d <= 0) | ~ok
        return torch.where(ok, edge_coverage(-d, width), torch.ones_like(d))

    covered, log_v = None, None
    partner = pairs if pairs is not None else ((None,) * K,) * F
    surface = list(range(F)) if groups is None else [int(g) for g in groups]
    last = {g: f for f, g in enumerate(surface)}  # a surface's sum is folded in after its last polygon
    cover: dict[int, torch.Tensor] = {}  # soft: each open surface's summed coverage, negated
    for f in range(F):
        by_axis = {}  # axis -> product (soft) / conjunction (hard) of that axis' edges, in edge order
        for k in range(K):
            j = partner[f][k]
            if j is not None and j < k:
                continue  # folded in with its partner
            axis = axes[f][k] if axes is not None else None
            t = edge(f, k, axis)
            if j is not None:  # the strip between antiparallel edges: c_k + c_j - 1, not c_k c_j
                axis = axis if axes is not None and axes[f][j] == axis else None
                tj = edge(f, j, axes[f][j] if axes is not None else None)
                t = t & tj if hard else strip_coverage(t, tj)
            prev = by_axis.get(axis)
            by_axis[axis] = t if prev is None else (prev & t if hard else prev * t)
        parts = [by_axis[a] for a in ("u", "v", None) if a in by_axis]
        if hard:
            inside = parts[0] & face_ok[..., f]
            for t in parts[1:]:
                inside = inside & t
            covered = inside if covered is None else covered | inside
        else:
            q = -parts[0] * face_ok[..., f]  # -p, negated and masked (0 or 1) on the smallest factor
            for t in parts[1:]:
                q = q * t
            g = surface[f]
            q = q if g not in cover else cover.pop(g) + q
            if last[g] > f:
                cover[g] = q
                continue
            lv = torch.log1p(q.clamp(min=-one_minus))
            log_v = lv if log_v is None else log_v + lv
    if hard:
        covered = covered.expand(torch.broadcast_shapes(covered.shape, u.shape, v.shape))
        return covered.to(u.dtype if u.is_floating_point() else alpha.dtype)
    return -torch.expm1(log_v).expand(torch.broadcast_shapes(log_v.shape, u.shape, v.shape))


def visibility(
    vertices: torch.Tensor,
    sources: torch.Tensor,
    wall_x: torch.Tensor,
    wall_z: torch.Tensor,
    depth: float,
    pixel_size: tuple[float, float],
    *,
    mode: str = "hard",
    width: float = 1.0,
    groups=None,
    facing: torch.Tensor | None = None,
    pairs=None,
) -> torch.Tensor:
    """Dense visibility of wall points from sources: 1 = lit, 0 = in the occluder's shadow.

    Args:
        vertices: (B, F, K, 3) posed occluder polygons, world metres (:meth:`Occluder.vertices`).
        sources: (S, 3) points farther from the wall than every vertex (y = 0: the scene plane).
        wall_x: (W,) and wall_z: (H,) wall sample coordinates (m).
        pixel_size: (dz, dx) wall pixel size in metres (the unit of ``width``).
        groups: optional (F,) surface ids (:func:`shadow`); facing: optional (B, S, F) bool, the
            polygons that shadow each source (a closed surface's front faces,
            :meth:`~torchperiscope.occluders.Occluder.facing`); pairs: optional antiparallel edge
            pairs (:func:`shadow`, :meth:`~torchperiscope.occluders.Occluder.edge_pairs`).
    Returns:
        (B, S, H, W) visibility in [0, 1]; differentiable in ``vertices`` when ``mode='soft'``.
    """
    check_shape(vertices, ["B", "F", "K", 3], "vertices")
    check_shape(sources, ["S", 3], "sources")
    check_shape(wall_x, ["W"], "wall_x")
    check_shape(wall_z, ["H"], "wall_z")
    for t, name in ((vertices, "vertices"), (sources, "sources"), (wall_x, "wall_x"), (wall_z, "wall_z")):
        check_finite(t, name)
    check_between(vertices, depth)
    nearest = float(vertices[..., 1].detach().min())
    if bool((sources[:, 1] >= nearest).any()):
        raise PeriscopeError(
            f"sources: expected every source farther from the wall than the occluder's every vertex "
            f"(y < {nearest:.4g}), got y up to {float(sources[:, 1].detach().max()):.4g}"
        )
    dz, dx = (check_positive(p, "pixel_size") for p in pixel_size)
    proj = project(vertices[:, None], sources[None, :, None, :], depth)  # (B, S, F, K, 2)
    scale = torch.tensor([1 / dx, 1 / dz], dtype=proj.dtype, device=proj.device)
    lines = edge_lines(proj * scale)
    if facing is not None:
        lines = (*lines[:4], lines[4] & facing)
    lines = tuple(t[:, :, None, None] for t in lines)  # broadcast over (H, W)
    u = (wall_x / dx).to(proj.dtype)[None, None, None, :]
    v = (wall_z / dz).to(proj.dtype)[None, None, :, None]
    return 1 - shadow(lines, u, v, mode, width, groups=groups, pairs=pairs)
