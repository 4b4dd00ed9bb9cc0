"""Shadows of occluder polygons on the wall, hard or soft (differentiable in the vertices).

A point source ``s`` on the scene plane (y = 0) and a polygon with vertices strictly between the
scene plane and the wall (0 < y < D) cast the polygon's central projection onto the wall y = D.
Distances on the wall are measured in *wall pixels* (x scaled by 1/pixel width, z by 1/pixel
height), so a soft width means the same on every axis.

* hard: a wall point is shadowed when it lies inside (or on the boundary of) a projected polygon.
* soft: the shadow as a camera pixel records it, blurred by ``width`` (pixels: lens blur, the
  penumbra of a finite source; annealed by the localization). A **parallelogram** (a card, a
  chair's plates, a bar) covers the product of its two strips, each ``c_i + c_j - 1`` of its
  antiparallel edges' coverages (``shadow``'s ``pairs``), an edge's coverage being a logistic step
  of scale ``width`` integrated over the pixel's one-pixel footprint across the edge
  (:func:`edge_coverage`): smooth, and exact for an axis-aligned rectangle under that separable
  kernel. An occluder with **any other polygon** (triangles of a mesh, a cylinder's cap) has every
  polygon cover exactly what a square box of a whole number of pixels, :func:`box_side`, sees of it
  (:func:`box_polygon_coverage`, by Green's theorem): one kernel, so that the terms of an edge shared
  within a surface cancel and a triangulated surface sums to its outline. Visibility is the union over
  surfaces, ``v = prod_g (1 - min(1, sum_{f in g} p_f))``. Both kernels are partitions of unity on
  the pixel grid (a shadow's summed coverage is its area), and as ``width -> 0`` both tend to the
  exact pixel-area coverage (the logistic one exactly for axis-aligned edges, to a one-pixel
  approximation for oblique ones). Degenerate projections (a source in a polygon's plane,
  coincident projected vertices) and zero-length edges are skipped, so values and gradients stay
  finite.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch

from ._checks import PeriscopeError, check_finite, check_positive, check_shape

__all__ = [
    "project",
    "EdgeLines",
    "edge_lines",
    "box_side",
    "box_polygon_coverage",
    "box_edge_terms",
    "takes_box_kernel",
    "real_edges",
    "edge_index",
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


class EdgeLines(NamedTuple):
    """Edges of projected convex polygons in pixel units (:func:`edge_lines`): ``alpha``, ``beta``,
    ``gamma`` (..., F, K) with ``d = alpha * u + beta * v + gamma`` the signed distance (pixels,
    positive outside) of point (u, v) to each edge's line; ``edge_ok`` (..., F, K) False for
    zero-length (padding) edges; ``face_ok`` (..., F) False for projections of (near) zero area;
    ``pu``, ``pv`` (..., F, K) the vertices (edge k runs from vertex k to vertex k + 1 mod K);
    ``orient`` (..., F) the sign of each projected polygon's area (+1: counter-clockwise in (u, v))."""

    alpha: torch.Tensor
    beta: torch.Tensor
    gamma: torch.Tensor
    edge_ok: torch.Tensor
    face_ok: torch.Tensor
    pu: torch.Tensor
    pv: torch.Tensor
    orient: torch.Tensor

    def map(self, fn) -> EdgeLines:
        """The same lines with ``fn`` applied to every field (e.g. to pad broadcast dims)."""
        return EdgeLines(*(fn(t) for t in self))


def edge_lines(proj: torch.Tensor, eps: float = 1e-9) -> EdgeLines:
    """Edge lines of projected convex polygons ``proj`` (..., F, K, 2), in pixel units (x / dx,
    z / dz). Padded polygons repeat their last vertex, which gives zero-length edges: they are
    flagged, not used. Returns an :class:`EdgeLines`."""
    a = proj
    b = torch.roll(proj, -1, dims=-2)
    e = b - a
    len2 = (e * e).sum(-1)
    edge_ok = len2 > eps * eps
    inv_len = torch.rsqrt(torch.where(edge_ok, len2, torch.ones_like(len2)))
    area2 = (a[..., 0] * b[..., 1] - b[..., 0] * a[..., 1]).sum(-1)  # twice the signed area
    face_ok = area2.abs() > eps
    orient = torch.where(area2 >= 0, torch.ones_like(area2), -torch.ones_like(area2))
    alpha = orient[..., None] * e[..., 1] * inv_len
    beta = -orient[..., None] * e[..., 0] * inv_len
    gamma = -(alpha * a[..., 0] + beta * a[..., 1])
    return EdgeLines(alpha, beta, gamma, edge_ok, face_ok, a[..., 0], a[..., 1], orient)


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


def box_side(width: float) -> int:
    """Side (pixels) of the square box kernel for soft ``width``: the whole number nearest to
    ``sqrt(1 + 4 pi^2 width^2)``, the side whose variance is that of :func:`edge_coverage`'s kernel
    (a one-pixel box convolved with a logistic of scale ``width``), at least 1. Whole, so that the
    box's copies on the pixel grid sum to one: a shadow's summed coverage is its area at every
    sub-pixel position (a side of 1.86 px would make it wobble by 7 % with the position)."""
    return max(1, round(math.sqrt(1 + 4 * math.pi**2 * check_positive(width, "width") ** 2)))


def box_edge_terms(au, av, bu, bv, u, v, side: int) -> torch.Tensor:
    """``int 1[|x - u| < side/2] clamp(t(x), 0, 1) dx`` along each edge a -> b (signed by its x
    direction), ``t = (y(x) - v) / side + 1/2`` on the edge's line: the edges' parts of
    :func:`box_polygon_coverage` (times -orient / side). With ``t`` running from ``t_p`` to
    ``t_q = t_p + A w`` over the clipped x range of width ``w`` (``A = dt/dx``), the integral is
    ``(F(t_q) - F(t_p)) / A``, ``F`` the antiderivative of the clamp, written as differences of
    nearby numbers (no cancellation), and ``w clamp(mid)`` where ``|A w| <= sqrt(eps)``."""
    h = side / 2
    du = bu - au  # per edge (no point dims yet)
    A = (bv - av) / torch.where(du != 0, du, torch.ones_like(du)) / side
    base = av / side - A * au + 0.5 - v / side  # t at x = 0
    p = torch.maximum(torch.minimum(au, bu), u - h)
    w = (torch.minimum(torch.maximum(au, bu), u + h) - p).clamp(min=0)
    tp = A * p + base
    d = A * w
    tq = tp + d
    cp, cq = tp.clamp(0, 1), tq.clamp(0, 1)
    num = (cq - cp) * (cq + cp) * 0.5 + (tq.clamp(min=1) - tp.clamp(min=1))
    small = d.abs() <= torch.finfo(d.dtype).eps ** 0.5
    safe = torch.where(A != 0, A, torch.ones_like(A))
    return torch.where(small, ((tp + tq) * 0.5).clamp(0, 1) * w, num / safe) * torch.sign(du)


def box_polygon_coverage(lines: EdgeLines, u, v, side: int, sides=None) -> torch.Tensor:
    """Exact fraction of a square box of side ``side`` (pixels, centred on each point (u, v))
    covered by each projected polygon, by Green's theorem: ``c = -(orient / side) sum_e int_e
    1[|x - u| < side/2] clamp(t, 0, 1) dx``, t the box's cumulative profile across y on the edge.
    Any convex polygon (triangles, slivers, many-sided outlines) is exact, and an edge shared by two
    polygons of one surface adds opposite terms, so their coverages sum to their union's.

    ``lines`` and the points as :func:`shadow`; ``sides``: the polygons' vertex counts
    (:meth:`~torchperiscope.occluders.Occluder.sides`), so that the padding edges are skipped
    (they add 0 anyway). Returns (broadcast point shape, F) in [0, 1], masked by ``face_ok``;
    continuous and piecewise smooth in the vertices.
    """
    F, K = lines.alpha.shape[-2], lines.alpha.shape[-1]
    dev = lines.pu.device
    fe, ke, ke1 = edge_index(F, K, sides, device=dev)
    a = (lines.pu[..., fe, ke], lines.pv[..., fe, ke])  # (..., E): every real edge's ends
    b = (lines.pu[..., fe, ke1], lines.pv[..., fe, ke1])
    terms = box_edge_terms(*a, *b, u[..., None], v[..., None], side)  # (..., P, E)
    per_face = torch.zeros(*terms.shape[:-1], F, dtype=terms.dtype, device=dev).index_add(-1, fe, terms)
    return (-lines.orient / side * per_face).clamp(0, 1) * lines.face_ok


def real_edges(n: int, K: int) -> tuple[int, ...]:
    """The edge indices of a polygon of ``n`` vertices padded to ``K`` (the padding repeats the
    last vertex): 0 .. n - 2 and the closing edge K - 1."""
    return (*range(n - 1), K - 1)


def edge_index(F: int, K: int, sides=None, skip=None, device=None):
    """Index tensors ``(face, start, end)``, each (E,), of every real edge of ``F`` polygons padded
    to ``K`` vertices (:func:`real_edges`; ``sides`` None: all ``K``); edge ``k`` of face ``f`` runs
    from vertex ``start`` to ``end``; ``skip(f, k)`` True leaves an edge out."""
    edges = [
        (f, k)
        for f in range(F)
        for k in real_edges(K if sides is None else int(sides[f]), K)
        if skip is None or not skip(f, k)
    ]
    fe, ke = (torch.tensor(t, device=device) for t in zip(*edges, strict=True))
    return fe, ke, (ke + 1) % K


def takes_box_kernel(pairs, sides, F: int, K: int) -> bool:
    """Whether :func:`shadow` covers the occluder's polygons by the box kernel: unless every polygon
    is a parallelogram (four real edges, each with its antiparallel partner in ``pairs``). Then all
    of them, so that one kernel covers the whole occluder (a surface's shared edges cancel)."""

    def para(f):
        real = range(K) if sides is None else real_edges(int(sides[f]), K)
        return pairs is not None and len(real) == 4 and all(pairs[f][k] is not None for k in real)

    return not all(para(f) for f in range(F))


def shadow(
    lines: EdgeLines,
    u: torch.Tensor,
    v: torch.Tensor,
    mode: str = "hard",
    width: float = 1.0,
    axes=None,
    groups=None,
    pairs=None,
    sides=None,
) -> torch.Tensor:
    """Shadowed fraction ``1 - visibility`` at pixel-unit points (u, v).

    ``lines`` from :func:`edge_lines` with shapes (..., F, K); ``u`` and ``v`` broadcast against
    ``(..., P)`` where P indexes points (e.g. (..., 1, Wb) and (..., Hb, 1) for a window; then the
    leading dims of ``lines`` must be padded with singleton point dims by the caller).

    Soft coverage of a polygon, two rules:

    * a **parallelogram** (``pairs``, F x K partner indices,
      :meth:`~torchperiscope.occluders.Occluder.edge_pairs`, pairs every edge with its antiparallel
      one): the product of its two strips, each ``max(c_i + c_j - 1, 0)`` of the pixel-integrated
      logistic edges (:func:`edge_coverage`, :func:`strip_coverage`): exact for parallel shadow
      edges (a sub-pixel bar shadows its area) and smooth. An axis-aligned rectangle is the
      separable kernel's exact coverage.
    * when **any polygon** is not a parallelogram (a triangle, a trapezoid, a many-sided outline;
      every polygon without ``pairs``), every polygon (:func:`takes_box_kernel`): the exact
      coverage of a square box of side :func:`box_side` ``(width)``, which has the logistic
      kernel's variance (:func:`box_polygon_coverage`, Green's theorem); one kernel for all, so
      that a surface's shared edges cancel. The product of edge coverages is wrong there: too dark
      at a triangle's acute corners, too light along an outline of many short edges (a 32-gon of
      3 px radius lost a third of its shadow).

    ``axes`` (optional, F x K codes): ``"u"`` for an edge whose line is vertical on the wall for
    every source (``beta == 0`` exactly, so ``d`` depends on ``u`` only), ``"v"`` for a horizontal
    one (``alpha == 0``), None otherwise (:meth:`~torchperiscope.occluders.Occluder.edge_axes`).
    Such an edge is evaluated on the shape of ``u`` (``v``) alone (the same values and gradients),
    so an axis-aligned rectangle's shadow costs one product per point.
    ``groups`` (optional, F surface ids, :class:`~torchperiscope.occluders.Occluder`): in soft mode
    the coverages of one surface's polygons add (clamped at 1) and surfaces combine as independent
    shadows, ``v = prod_g (1 - min(1, sum_{f in g} p_f))``; without, every polygon is its own.
    ``sides`` (optional, F vertex counts, :meth:`~torchperiscope.occluders.Occluder.sides`): the
    padding edges of shorter polygons are skipped instead of evaluated and masked.
    Hard mode is the point-in-polygon test. Returns a tensor of the broadcast point shape, in [0, 1].
    """
    alpha, beta, gamma, edge_ok, face_ok = lines[:5]
    F, K = alpha.shape[-2], alpha.shape[-1]
    if mode not in ("hard", "soft"):
        raise PeriscopeError(f"visibility: expected mode 'hard' or 'soft', got {mode!r}")
    hard = mode == "hard"
    if not hard:
        width = check_positive(width, "width")
        side = box_side(width)
        one_minus = 1 - torch.finfo(alpha.dtype).eps * 4

    def edge(f, k, axis):  # hard: inside the edge's half-plane (or a skipped edge); soft: its coverage
        a, b, c, ok = alpha[..., f, k], beta[..., f, k], gamma[..., f, k], edge_ok[..., f, k]
        d = a * u + c if axis == "u" else b * v + c if axis == "v" else a * u + b * v + c
        if hard:
            return (d <= 0) | ~ok
        return torch.where(ok, edge_coverage(-d, width), torch.ones_like(d))

    def strips(f, real):  # hard: inside every edge; soft: a parallelogram's product of strips
        by_axis = {}  # axis -> product (soft) / conjunction (hard) of that axis' edges, in edge order
        for k in real:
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
        return [by_axis[a] for a in ("u", "v", None) if a in by_axis]

    covered, log_v = None, None
    partner = pairs if pairs is not None else ((None,) * K,) * F
    surface = list(range(F)) if groups is None else [int(g) for g in groups]

    def real(f):
        return range(K) if sides is None else real_edges(int(sides[f]), K)

    if hard:
        for f in range(F):
            parts = strips(f, real(f))
            inside = parts[0] & face_ok[..., f]
            for t in parts[1:]:
                inside = inside & t
            covered = inside if covered is None else covered | inside
    else:
        if takes_box_kernel(pairs, sides, F, K):  # every polygon by the box kernel
            c = box_polygon_coverage(lines, u, v, side, sides)  # (..., P, F)
            gid = sorted(set(surface))
            if len(gid) < F:  # sum over each surface's polygons
                col = {g: i for i, g in enumerate(gid)}
                at = torch.tensor([col[g] for g in surface], device=c.device)
                c = torch.zeros(*c.shape[:-1], len(gid), dtype=c.dtype, device=c.device).index_add(-1, at, c)
            log_v = torch.log1p(-c.clamp(max=one_minus)).sum(-1)
        else:  # parallelograms: products of strips
            last = {g: f for f, g in enumerate(surface)}  # a surface is folded in after its last polygon
            cover: dict[int, torch.Tensor] = {}  # each open surface's summed coverage, negated
            for f in range(F):
                parts = strips(f, real(f))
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
    sides=None,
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
            pairs (:func:`shadow`, :meth:`~torchperiscope.occluders.Occluder.edge_pairs`); sides:
            optional polygon vertex counts (:meth:`~torchperiscope.occluders.Occluder.sides`).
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
        lines = lines._replace(face_ok=lines.face_ok & facing)
    lines = lines.map(lambda t: t[:, :, None, None])  # broadcast over (H, W)
    u = (wall_x / dx).to(proj.dtype)[None, None, None, :]
    v = (wall_z / dz).to(proj.dtype)[None, None, :, None]
    return 1 - shadow(lines, u, v, mode, width, groups=groups, pairs=pairs, sides=sides)
