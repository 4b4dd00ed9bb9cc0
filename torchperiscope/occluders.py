"""Occluders: trimesh meshes turned into planar convex polygons, posed by a translation (+ rotation).

An :class:`Occluder` holds its polygons in *local* metres relative to its reference point. A pose
``theta`` (B, 3) is the world position of the reference point; (B, 6) adds an axis-angle rotation
(radians) about it. Vertices flagged ``floor`` (a bar or chair legs that stand on the floor) get
world z = 0 whatever the pose, so a support always reaches the floor.

Presets and their reference points:

* :func:`card` -- a square in a plane of constant y, reference = lower-left corner (smallest x, z).
* :func:`card_with_bar` -- the D11 card on a vertical bar (0.0055 wide) under its centre down to z = 0.
* :func:`chair` -- the 12-plate cardboard chair of the published "Chair" experiment, reference =
  the seat's front-left corner (smallest x, y; the seat's z).
* :func:`load_mesh` -- any file trimesh reads (OBJ/STL/PLY/GLB), in world metres, reference = the
  file's origin.

Coplanar adjacent triangles are merged into one convex polygon where they form one, so that a card
made of two triangles has no internal edge (in soft visibility every polygon edge is a shadow edge).
"""

from __future__ import annotations

import functools
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from ._checks import PeriscopeError, as_batch, check_finite, check_positive, check_shape
from .visibility import real_edges

__all__ = [
    "Occluder",
    "card",
    "card_with_bar",
    "chair",
    "load_mesh",
    "from_name",
    "from_polygons",
    "axis_angle_to_matrix",
]


@dataclass(frozen=True)
class Occluder:
    """Planar convex polygons ``polygons`` (F, K, 3) in local metres, ``valid`` (F, K) marks real
    vertices (shorter polygons are padded by repeating their last vertex), ``floor`` (F, K) marks
    vertices pinned to z = 0 in world coordinates.

    ``groups`` (F,), optional: polygons joined by shared edges into one surface carry one group
    id, and soft visibility adds their coverages (they tile the surface) instead of combining them
    as independent shadows, which left a seam of light along every shared edge. ``normals``
    (F, 3), optional, for a closed surface: outward unit normals; a polygon then shadows only the
    sources it faces (the silhouette of a closed surface is the union of its front faces, and its
    back faces would darken the outline twice)."""

    polygons: torch.Tensor
    valid: torch.Tensor
    floor: torch.Tensor
    name: str = "mesh"
    groups: torch.Tensor | None = None
    normals: torch.Tensor | None = None

    def __post_init__(self):
        b = check_shape(self.polygons, ["F", "K", 3], "occluder.polygons")
        check_shape(self.valid, [b["F"], b["K"]], "occluder.valid")
        check_shape(self.floor, [b["F"], b["K"]], "occluder.floor")
        if self.groups is not None:
            check_shape(self.groups, [b["F"]], "occluder.groups")
        if self.normals is not None:
            check_shape(self.normals, [b["F"], 3], "occluder.normals")
        if b["F"] == 0:
            raise PeriscopeError("occluder: the mesh has no faces")
        check_finite(self.polygons, "occluder.polygons")

    @property
    def n_faces(self) -> int:
        return self.polygons.shape[0]

    def is_axis_aligned_rectangles(self) -> bool:
        """True when every polygon is an axis-aligned rectangle in a plane of constant y (its
        shadow from a point is a rectangle: the transport's separable fast path applies)."""
        P, v = self.polygons, self.valid
        if not bool((v.sum(1) == 4).all()) or P.shape[1] != 4:
            return False
        y = P[..., 1]
        if not bool(((y - y[:, :1]).abs() < 1e-12).all()):
            return False
        for c in (0, 2):
            vals = P[..., c]
            lo, hi = vals.min(1, keepdim=True).values, vals.max(1, keepdim=True).values
            at_edge = ((vals - lo).abs() < 1e-12) | ((vals - hi).abs() < 1e-12)
            if not bool(at_edge.all()) or not bool(((vals - lo).abs() < 1e-12).sum(1).eq(2).all()):
                return False
        return True

    def edge_axes(self) -> tuple[tuple[str | None, ...], ...]:
        """Per polygon and edge (F x K; edge k joins vertices k and k + 1), the wall axis its
        shadow edge is parallel to under *translation* poses, for every point source on y = 0:
        ``"u"`` (vertical: both ends share x and y), ``"v"`` (horizontal: both ends share y and
        world z, i.e. the same local z or both on the floor), None otherwise. Exact comparisons,
        so the projected edge's other coordinate difference is exactly 0 (see
        :func:`~torchperiscope.visibility.shadow`'s ``axes``)."""
        P, fl = self.polygons, self.floor
        Q, fq = torch.roll(P, -1, dims=1), torch.roll(fl, -1, dims=1)
        same_y = P[..., 1] == Q[..., 1]
        u = same_y & (P[..., 0] == Q[..., 0])
        v = same_y & ((fl & fq) | (~fl & ~fq & (P[..., 2] == Q[..., 2])))
        return tuple(
            tuple("u" if a else "v" if b else None for a, b in zip(ru.tolist(), rv.tolist(), strict=True))
            for ru, rv in zip(u, v, strict=True)
        )

    def edge_pairs(self) -> tuple[tuple[int | None, ...], ...]:
        """Per polygon and edge (F x K), the opposite edge antiparallel to it in 3-D (a
        parallelogram's or a trapezoid's parallel sides), or None. Soft visibility covers the
        strip between such a pair by ``c_i + c_j - 1`` (exact when their shadows are parallel:
        a sub-pixel bar casts its true shadow area) instead of ``c_i c_j`` (:func:`~torchperiscope.
        visibility.shadow`'s ``pairs``). Rigid poses keep 3-D directions, so the pairing is static."""
        return _edge_pairs(self)

    def sides(self) -> tuple[int, ...]:
        """Each polygon's vertex count (F,); its real edges are :func:`~torchperiscope.visibility.
        real_edges` (the padding repeats the last vertex), which soft visibility evaluates alone
        (:func:`~torchperiscope.visibility.shadow`'s ``sides``)."""
        return tuple(int(n) for n in self.valid.sum(1).tolist())

    def vertices(self, pose: torch.Tensor) -> torch.Tensor:
        """World vertices (B, F, K, 3) for poses (B, 3) or (B, 6); differentiable in ``pose``."""
        pose = check_pose(pose)
        P = self.polygons.to(dtype=pose.dtype, device=pose.device)
        if pose.shape[1] == 6:
            R = axis_angle_to_matrix(pose[:, 3:])  # (B, 3, 3)
            V = torch.einsum("bij,fkj->bfki", R, P)
        else:
            V = P.unsqueeze(0).expand(pose.shape[0], -1, -1, -1)
        V = V + pose[:, None, None, :3]
        floor = self.floor.to(pose.device)
        if bool(floor.any()):
            V = torch.cat(
                [V[..., :2], torch.where(floor, torch.zeros_like(V[..., 2]), V[..., 2])[..., None]], -1
            )
        return V

    def facing(self, pose: torch.Tensor, V: torch.Tensor, sources: torch.Tensor) -> torch.Tensor | None:
        """Whether each polygon faces each source, ``(B, *S, F)`` for posed vertices ``V`` (B, F, K, 3)
        and sources (*S, 3) (None without ``normals``: every polygon counts)."""
        if self.normals is None:
            return None
        n = self.normals.to(dtype=V.dtype, device=V.device)
        if pose.shape[1] == 6:
            n = torch.einsum("bij,fj->bfi", axis_angle_to_matrix(pose[:, 3:].to(V.dtype)), n)
        n = n.expand(V.shape[0], -1, -1)
        lead = sources.shape[:-1]
        n = n.reshape(V.shape[0], *(1,) * len(lead), -1, 3)
        c = V[:, :, 0].reshape(V.shape[0], *(1,) * len(lead), -1, 3)  # a vertex of each polygon
        return ((sources[..., None, :] - c) * n).sum(-1).detach() > 0

    def to_trimesh(self, pose: torch.Tensor | None = None):
        """The polygons (fan-triangulated) as a ``trimesh.Trimesh`` in world metres."""
        import trimesh

        V = (self.polygons if pose is None else self.vertices(pose.reshape(1, -1))[0]).detach().cpu().numpy()
        verts, faces = [], []
        for f in range(V.shape[0]):
            k = int(self.valid[f].sum())
            base = len(verts)
            verts.extend(V[f, :k])
            faces.extend([base, base + i, base + i + 1] for i in range(1, k - 1))
        return trimesh.Trimesh(np.asarray(verts), np.asarray(faces), process=False)


@functools.lru_cache(maxsize=64)
def _edge_pairs(occluder: Occluder) -> tuple[tuple[int | None, ...], ...]:
    """:meth:`Occluder.edge_pairs`, from the local polygons (once per occluder)."""
    P = occluder.polygons.to(torch.float64)
    E = torch.roll(P, -1, dims=1) - P  # edge k: vertex k -> k + 1 (padding: zero length)
    L = E.norm(dim=-1)
    out = []
    for f in range(P.shape[0]):
        real = [k for k in range(P.shape[1]) if float(L[f, k]) > 1e-9 * float(L[f].max())]
        row: list[int | None] = [None] * P.shape[1]
        n = len(real)
        for a in range(n):
            for b in range(a + 2, n - (a == 0)):  # not neighbours around the polygon
                i, j = real[a], real[b]
                if float(E[f, i] @ E[f, j]) < -(1 - 1e-9) * float(L[f, i] * L[f, j]):
                    row[i], row[j] = j, i
        out.append(tuple(row))
    return tuple(out)


MANY_OBLIQUE = 1024  # load_mesh warns above this many oblique shadow edges (soft visibility's cost)
MAX_ANGLE = 1000.0  # rad: the largest rotation angle (axis-angle norm) that check_pose accepts


def check_pose(pose: torch.Tensor, name: str = "pose") -> torch.Tensor:
    """Validate occluder poses: (B, 3) translations or (B, 6) translation + axis-angle, finite."""
    if not isinstance(pose, torch.Tensor):
        pose = torch.as_tensor(pose, dtype=torch.float64)
    if pose.ndim == 1:
        pose = pose.unsqueeze(0)
    if pose.ndim != 2 or pose.shape[1] not in (3, 6) or pose.shape[0] == 0:
        raise PeriscopeError(f"{name}: expected shape (B, 3) or (B, 6), B >= 1, got {tuple(pose.shape)}")
    if not pose.is_floating_point():
        pose = pose.to(torch.float64)
    check_finite(pose, name)
    if pose.shape[1] == 6:
        r = pose[:, 3:].detach().double()
        scale = r.abs().amax(-1, keepdim=True).clamp_min(1e-300)  # no overflow for absurd angles
        angle = float((scale[:, 0] * (r / scale).norm(dim=-1)).amax())
        if angle > MAX_ANGLE:
            raise PeriscopeError(
                f"{name}: rotation angle of {angle:.3g} rad (axis-angle, radians); expected at most "
                f"{MAX_ANGLE:g} rad (beyond that a float32 angle loses 0.1 mrad to rounding, and its "
                "square overflows float32 from 1.8e19 rad)"
            )
    return pose


def axis_angle_to_matrix(r: torch.Tensor) -> torch.Tensor:
    """Rodrigues: axis-angle (B, 3) or (3,) in radians -> rotation matrices (B, 3, 3) or (3, 3),
    smooth at 0."""
    r, single = as_batch(r, 2, "axis-angle")
    check_shape(r, ["B", 3], "axis-angle")
    theta2 = (r * r).sum(-1, keepdim=True)[..., None]  # (B, 1, 1)
    small = theta2 < 1e-8
    t2 = torch.where(small, torch.ones_like(theta2), theta2)
    theta = t2.sqrt()
    a = torch.where(small, 1 - theta2 / 6, torch.sin(theta) / theta)
    b = torch.where(small, 0.5 - theta2 / 24, (1 - torch.cos(theta)) / t2)
    zero = torch.zeros_like(r[:, 0])
    Kx = torch.stack([zero, -r[:, 2], r[:, 1], r[:, 2], zero, -r[:, 0], -r[:, 1], r[:, 0], zero], -1)
    Kx = Kx.reshape(-1, 3, 3)
    eye = torch.eye(3, dtype=r.dtype, device=r.device).expand_as(Kx)
    R = eye + a * Kx + b * (Kx @ Kx)
    return R[0] if single else R


def _rect_y(x0, x1, z0, z1, y, floor_low=False):
    """Axis-aligned rectangle in the plane of constant y, corners counter-clockwise in (x, z)."""
    pts = [[x0, y, z0], [x1, y, z0], [x1, y, z1], [x0, y, z1]]
    return pts, [floor_low, floor_low, False, False]


def _rect_z(x0, x1, y0, y1, z):
    return [[x0, y0, z], [x1, y0, z], [x1, y1, z], [x0, y1, z]], [False] * 4


def from_polygons(polygons, floor=None, name: str = "mesh", groups=None, normals=None) -> Occluder:
    """Build an occluder from a list of planar convex polygons (each a (k, 3) array, any vertex
    order: they are sorted around their centroid), ``floor`` an optional list of per-vertex flags,
    ``groups`` / ``normals`` optional per-polygon surface ids and outward normals
    (:class:`Occluder`). Zero-area polygons are dropped; non-finite, non-planar or non-convex ones
    raise."""
    polys = [np.asarray(p, dtype=np.float64) for p in polygons]
    if not polys:
        raise PeriscopeError("occluder: the mesh has no faces")
    floor = floor if floor is not None else [[False] * len(p) for p in polys]
    if len(floor) != len(polys):
        raise PeriscopeError(f"occluder.floor: expected flags for {len(polys)} polygons, got {len(floor)}")
    out, flags, kept = [], [], []
    for i, (p, fl) in enumerate(zip(polys, floor, strict=True)):
        if p.ndim != 2 or p.shape[1] != 3 or len(p) < 3:
            raise PeriscopeError(f"occluder: each polygon must be (k >= 3, 3), got {p.shape}")
        if not np.isfinite(p).all():
            raise PeriscopeError(f"occluder: polygon {i} has non-finite vertex coordinates")
        fl = np.asarray(fl, dtype=bool)
        if fl.shape != (len(p),):
            raise PeriscopeError(
                f"occluder.floor: expected one flag per vertex ({len(p)}) for polygon {i}, "
                f"got shape {fl.shape}"
            )
        order = _convex_order(p)
        if order is None:  # degenerate: zero area
            continue
        defect = _defect(p[order])
        if defect is not None:
            raise PeriscopeError(
                f"occluder: polygon {i} is {defect}; the visibility code needs planar convex polygons "
                "(split it into convex parts)"
            )
        out.append(p[order])
        flags.append(fl[order])
        kept.append(i)
    if not out:
        raise PeriscopeError("occluder: every face is degenerate (zero area)")
    K = max(len(p) for p in out)
    P = np.stack([np.concatenate([p, np.repeat(p[-1:], K - len(p), 0)]) for p in out])
    V = np.stack([np.arange(K) < len(p) for p in out])
    Fl = np.stack([np.concatenate([f, np.repeat(f[-1:], K - len(f))]) for f in flags])
    g = None if groups is None else torch.as_tensor(np.asarray(groups)[kept], dtype=torch.long)
    n = None if normals is None else torch.as_tensor(np.asarray(normals, dtype=np.float64)[kept])
    return Occluder(torch.from_numpy(P), torch.from_numpy(V), torch.from_numpy(Fl), name, g, n)


def _convex_order(p: np.ndarray, tol: float = 1e-12):
    """Indices ordering a planar polygon's vertices around its centroid; None if it has no area."""
    c = p.mean(0)
    _, s, vt = np.linalg.svd(p - c)
    if s.size < 2 or s[1] <= tol * max(s[0], 1e-300):
        return None
    u, v = (p - c) @ vt[0], (p - c) @ vt[1]
    return np.argsort(np.arctan2(v, u))


def _defect(p: np.ndarray, rtol: float = 1e-6) -> str | None:
    """Why vertices (k, 3) ordered around their centroid are not a planar convex polygon ("not
    planar", "not convex"), to ``rtol`` of its size or coordinates (whichever is larger); None if
    they are one."""
    c = p.mean(0)
    _, s, vt = np.linalg.svd(p - c)
    tol = rtol * max(s[0], float(np.abs(p).max()))
    if s.size > 2 and s[2] > tol:
        return "not planar"
    uv = (p - c) @ vt[:2].T
    e = np.roll(uv, -1, 0) - uv  # edge k: vertex k -> k + 1
    f = np.roll(e, -1, 0)
    turn = (e[:, 0] * f[:, 1] - e[:, 1] * f[:, 0]) / np.maximum(
        np.hypot(e[:, 0], e[:, 1]) + np.hypot(f[:, 0], f[:, 1]), 1e-300
    )
    if turn.min() < -tol and turn.max() > tol:  # turns both ways (convex: all one way, either)
        return "not convex"
    return None


def card(size: float = 0.075) -> Occluder:
    """A square card of side ``size`` (m) in a plane of constant y; reference = lower-left corner."""
    s = check_positive(size, "occluder.size")
    pts, fl = _rect_y(0.0, s, 0.0, s, 0.0)
    return from_polygons([pts], [fl], name="card")


def card_with_bar(size: float = 0.075, bar_width: float = 0.0055) -> Occluder:
    """The D11 occluder: a card of side ``size`` on a vertical bar ``bar_width`` wide under its
    centre, from the card's bottom edge down to the floor z = 0; reference = the card's lower-left corner."""
    s = check_positive(size, "occluder.size")
    b = check_positive(bar_width, "occluder.bar_width")
    c, fc = _rect_y(0.0, s, 0.0, s, 0.0)
    bar, fb = _rect_y(s / 2 - b / 2, s / 2 + b / 2, -1.0, 0.0, 0.0, floor_low=True)
    return from_polygons([c, bar], [fc, fb], name="card_with_bar")


def chair(size: float = 0.075) -> Occluder:
    """The cardboard chair of the published "Chair" experiment (dimensions scale with ``size``, the
    seat's side, 0.075 m as built); reference = the seat's front-left corner c.

    Seat in the plane z = c.z with a second plate 4 mm below; back in y = c.y + s rising from the
    seat; four legs (0.2 s wide) at x offsets 0 and 0.8 s, y offsets 0 and s, plus four more leg
    faces at y offsets s/15 and 14 s/15, down to z = 0; a cross bar in y = c.y from 0.8 s to s below the seat.
    """
    s = check_positive(size, "occluder.size")
    k = s / 0.075
    parts, flags = [], []

    def add(pf):
        parts.append(pf[0])
        flags.append(pf[1])

    add(_rect_z(0, s, 0, s, 0.0))
    add(_rect_z(0, s, 0, s, -0.004 * k))
    add(_rect_y(0, s, 0, s, s))
    leg = 0.015 * k
    for y in (0.0, s, 0.005 * k, 0.070 * k):
        for x0 in (0.0, 0.060 * k):
            add(_rect_y(x0, x0 + leg, -1.0, 0.0, y, floor_low=True))
    add(_rect_y(0, s, -0.075 * k, -0.060 * k, 0.0))
    return from_polygons(parts, flags, name="chair")


def from_name(name: str, size: float = 0.05) -> Occluder:
    """A preset by name (``card``, ``card_with_bar``, ``chair``; ``size`` metres) or a mesh file's
    path (:func:`load_mesh`; ``size`` unused)."""
    if name in PRESETS:
        return PRESETS[name](size)
    path = Path(name)
    if not path.is_file():
        raise PeriscopeError(f"occluder.mesh: no such file: {path}")
    st = path.stat()
    return _load_mesh_cached(str(path.resolve()), st.st_mtime_ns, st.st_size)


PRESETS = {"card": card, "card_with_bar": card_with_bar, "chair": chair}  # name -> builder(size)


@functools.lru_cache(maxsize=8)
def _load_mesh_cached(path: str, mtime_ns: int, size: int) -> Occluder:
    """:func:`load_mesh`, once per file version (the config check and the pipeline read the same)."""
    return load_mesh(path)


def load_mesh(path: str | Path) -> Occluder:
    """Read a mesh file (anything trimesh reads) in world metres; reference point = the file's origin.

    Degenerate faces are dropped; coplanar adjacent triangles forming a convex polygon are merged.
    Polygons joined by shared edges form one surface (``Occluder.groups``: soft visibility adds
    their coverages, and the box kernel's terms of a shared edge cancel), and a closed mesh
    (watertight, consistently wound) gets outward normals (``Occluder.normals``: only its faces
    toward a source shadow it). Against the pixel-integrated exact shadow at width 0.05 px, soft
    visibility is then off by 0.038 for a closed box (its faces rectangles: logistic strips; 0.25
    with its faces as independent shadows), 0.003 for a 320-face icosphere and 0.013 for a
    32-sided cylinder (until 2026-12-18, with a polygon's coverage the product of its edges':
    0.64 for the icosphere). Hard visibility, which the reconstruction and the simulation use, is
    exact.
    """
    import trimesh

    path = Path(path)
    if not path.is_file():
        raise PeriscopeError(f"occluder.mesh: no such file: {path}")
    try:
        mesh = trimesh.load(path, force="mesh", process=True)
    except Exception as e:  # trimesh raises many types for unreadable files
        raise PeriscopeError(f"occluder.mesh: cannot read {path}: {e}") from None
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise PeriscopeError(f"occluder.mesh: {path} holds no triangle faces")
    if not np.isfinite(mesh.vertices).all():
        raise PeriscopeError(f"occluder.mesh: {path} has non-finite vertex coordinates")
    mesh.update_faces(mesh.nondegenerate_faces())
    if len(mesh.faces) == 0:
        raise PeriscopeError(f"occluder.mesh: every face of {path} is degenerate")
    adj, n = mesh.face_adjacency, mesh.face_normals
    folded = int(((n[adj[:, 0]] * n[adj[:, 1]]).sum(1) < -0.999).sum()) if len(adj) else 0
    if folded:  # neighbours folded flat onto each other: they overlap
        warnings.warn(
            f"occluder.mesh: {path.name}: {folded} pair(s) of neighbouring faces lie folded onto each "
            "other (opposite normals in one plane): a double-sided sheet, or a concave polygon that the "
            "reader fan-triangulated into overlapping triangles (an L read as a square); the shape may "
            "not be the one meant: give one side, and split concave faces into convex ones",
            UserWarning,
            stacklevel=2,
        )
    polygons, owner = [], np.full(len(mesh.faces), -1)  # owner: each face's polygon
    areas = mesh.area_faces
    for facet in mesh.facets:
        pts = mesh.vertices[np.unique(mesh.faces[facet])]
        order = _convex_order(pts)
        if order is None:
            continue
        hull = _hull_2d(pts)
        ok = hull is not None and _defect(pts[hull[0]]) is None  # a non-planar facet keeps its triangles
        if ok and abs(hull[1] - areas[facet].sum()) <= 1e-9 * max(hull[1], 1e-300):
            owner[facet] = len(polygons)
            polygons.append(pts[hull[0]])
    rest = np.flatnonzero(owner < 0)  # faces left as triangles
    owner[rest] = len(polygons) + np.arange(len(rest))
    polygons.extend(mesh.vertices[f] for f in mesh.faces[rest])
    pairs = owner[adj] if len(adj) else np.zeros((0, 2), int)
    pairs = pairs[pairs[:, 0] != pairs[:, 1]]  # edges shared between polygons
    groups = np.arange(len(polygons))  # surfaces: polygons joined by shared edges (union-find)
    for a, b in pairs:
        ra, rb = _root(groups, a), _root(groups, b)
        groups[max(ra, rb)] = min(ra, rb)
    groups = np.array([_root(groups, i) for i in range(len(polygons))])
    normals = None
    if mesh.is_watertight and mesh.is_winding_consistent:  # closed: outward normals, back faces culled
        if mesh.volume < 0:
            mesh.invert()
        normals = np.zeros((len(polygons), 3))
        normals[owner] = mesh.face_normals
    occ = from_polygons(polygons, name=path.stem, groups=groups, normals=normals)
    axes, sides, K = occ.edge_axes(), occ.sides(), occ.polygons.shape[1]
    oblique = sum(axes[f][k] is None for f in range(occ.n_faces) for k in real_edges(sides[f], K))
    if oblique > MANY_OBLIQUE:
        warnings.warn(
            f"occluder.mesh: {path.name}: {oblique} of its edges cast oblique shadow edges (neither "
            "vertical nor horizontal on the wall): soft visibility, used to localize and refine, "
            "evaluates each of them over the pixels it crosses, so its cost grows with their number "
            "(per soft transport at 16 x 16 patches by 32 x 32 pixels, 2 threads: a 16-sided can, 64 "
            "such edges, 0.2 s; a 320-face icosphere, about 900, 0.7 s; a 1280-face one, 3776, 2.1 s; "
            "a 5120-face one, 15232, 16 s; thousands of evaluations make a search). Simplify the mesh "
            "(fewer, larger faces; boxes as 6 quads) before localizing with it",
            UserWarning,
            stacklevel=2,
        )
    return occ


def _root(parent: np.ndarray, i: int) -> int:
    while parent[i] != i:
        parent[i] = parent[parent[i]]
        i = parent[i]
    return int(i)


def _hull_2d(pts: np.ndarray):
    """Convex hull of coplanar points: (vertex indices in order, area) or None."""
    from scipy.spatial import ConvexHull, QhullError

    c = pts.mean(0)
    _, _, vt = np.linalg.svd(pts - c)
    uv = (pts - c) @ vt[:2].T
    try:
        h = ConvexHull(uv)
    except QhullError:
        return None
    return h.vertices, h.volume
