"""Hard/soft visibility: edge cases stay finite in values and gradients."""

import pytest
import torch
from _setups import d11, pose

from torchperiscope._checks import PeriscopeError
from torchperiscope.analysis import cfov_mask
from torchperiscope.occluders import card, from_polygons, load_mesh
from torchperiscope.transport import transport_matrix
from torchperiscope.visibility import box_side, check_between, edge_coverage, project, visibility

D = 1.0
XS = torch.linspace(0.05, 0.95, 10, dtype=torch.float64)  # pixel pitch 0.1
ZS = torch.linspace(0.95, 0.05, 10, dtype=torch.float64)
PIX = (0.1, 0.1)


def _vis(V, S, **kw):
    return visibility(V, S, XS, ZS, D, PIX, **kw)


def _square(x0, z0, s, y=0.5):
    return torch.tensor(
        [[[[x0, y, z0], [x0 + s, y, z0], [x0 + s, y, z0 + s], [x0, y, z0 + s]]]], dtype=torch.float64
    )


def test_hard_mask_counts_pixel_centres_inside():
    src = torch.tensor([[0.0, 0.0, 0.0]], dtype=torch.float64)
    # square [0.1, 0.3]^2 at y = 0.5 projects (x2) to [0.2, 0.6]^2: pixel centres 0.25 .. 0.55 -> 4 x 4
    v = _vis(_square(0.1, 0.1, 0.2), src)
    assert int((v == 0).sum()) == 16
    assert bool(((v == 0) | (v == 1)).all())


@pytest.mark.parametrize(
    "V,label",
    [
        (_square(0.125, 0.125, 0.1), "projected vertices on pixel centres"),  # corners project to 0.25, 0.45
        (
            torch.tensor(
                [[[[0.2, 0.5, 0.2], [0.2, 0.5, 0.2], [0.3, 0.5, 0.3], [0.3, 0.5, 0.2]]]], dtype=torch.float64
            ),
            "coincident vertices",
        ),
        (
            torch.tensor(
                [[[[0.2, 0.5, 0.2], [0.25, 0.5, 0.25], [0.3, 0.5, 0.3], [0.3, 0.5, 0.3]]]],
                dtype=torch.float64,
            ),
            "degenerate (collinear) face",
        ),
        (
            torch.tensor(
                [[[[0.2, 0.3, 0.0], [0.3, 0.6, 0.0], [0.3, 0.6, 0.2], [0.2, 0.3, 0.2]]]], dtype=torch.float64
            ),
            "source in the face's plane",
        ),
    ],
)
@pytest.mark.parametrize("mode", ["hard", "soft"])
def test_edge_cases_are_finite(V, label, mode):
    src = torch.tensor([[0.0, 0.0, 0.0], [0.1, 0.0, 0.0]], dtype=torch.float64)
    Vr = V.clone().requires_grad_(True)
    v = _vis(Vr, src, mode=mode, width=0.5)
    assert bool(torch.isfinite(v).all()), label
    assert bool(((v >= 0) & (v <= 1)).all()), label
    if mode == "soft":
        (g,) = torch.autograd.grad(v.sum(), Vr)
        assert bool(torch.isfinite(g).all()), label


def test_source_in_face_plane_casts_no_area_shadow():
    # the plane x = 0.5 - 0.5 z/... contains the source (0, 0, 0): vertices on the line x = y * 0.5/0.5
    V = torch.tensor(
        [[[[0.25, 0.25, 0.1], [0.5, 0.5, 0.1], [0.5, 0.5, 0.3], [0.25, 0.25, 0.3]]]], dtype=torch.float64
    )
    v = _vis(V, torch.tensor([[0.0, 0.0, 0.0]], dtype=torch.float64), mode="hard")
    assert bool((v == 1).all())


def test_merged_mesh_has_no_soft_seam(tmp_path):
    """A card read as two triangles is merged into one polygon: no internal soft edge at the diagonal,
    unlike the same two triangles kept apart."""
    verts = [[0.2, 0.5, 0.2], [0.4, 0.5, 0.2], [0.4, 0.5, 0.4], [0.2, 0.5, 0.4]]
    (tmp_path / "card.obj").write_text(
        "".join("v {} {} {}\n".format(*v) for v in verts) + "f 1 2 3\nf 1 3 4\n"
    )
    src = torch.tensor([[0.0, 0.0, 0.0]], dtype=torch.float64)
    zero = torch.zeros(1, 3, dtype=torch.float64)
    merged = _vis(load_mesh(tmp_path / "card.obj").vertices(zero), src, mode="soft", width=0.3)
    split = _vis(
        from_polygons([verts[:3], [verts[0], verts[2], verts[3]]]).vertices(zero), src, mode="soft", width=0.3
    )
    inside = merged[0, 0][(ZS > 0.52) & (ZS < 0.68)][:, (XS > 0.52) & (XS < 0.68)]  # shadow is [0.4, 0.8]^2
    outer = 2 * float(edge_coverage(torch.tensor(-1.5, dtype=torch.float64), 0.3))  # two edges 1.5 px away
    assert float(inside.max()) < 1.05 * outer
    assert float(split[0, 0][(ZS > 0.52) & (ZS < 0.68)][:, (XS > 0.52) & (XS < 0.68)].max()) > 0.1


def test_visibility_rejects_vertices_outside_the_slab():
    with pytest.raises(PeriscopeError, match="behind the wall"):
        _vis(_square(0.1, 0.1, 0.2, y=1.5), torch.zeros(1, 3, dtype=torch.float64))
    # NaN vertices (a rotation that overflowed Rodrigues) are refused, not compared as in range
    with pytest.raises(PeriscopeError, match=r"occluder: posed vertices are not finite \(pose rotation"):
        check_between(_square(0.1, 0.1, 0.2) * float("nan"), D)
    huge = pose(0.52, 0.57, 0.3, 1e155, 0, 0)  # refused by the pose check before that
    with pytest.raises(PeriscopeError, match=r"pose: rotation angle of 1e\+155 rad"):
        transport_matrix(d11(), card(0.05), huge, quadrature=1)
    with pytest.raises(PeriscopeError, match=r"pose: rotation angle of 1e\+155 rad"):
        cfov_mask(d11(), card(0.05), huge)


def test_a_closed_mesh_shadows_as_its_surface_not_as_independent_faces(tmp_path):
    """A closed box (6 quads): with its faces as one surface and only the faces toward the source
    shadowing, soft visibility at width 0.05 px is within 0.05 of the exact shadow integrated over
    each pixel (24 x 24 samples), where its faces as independent shadows were off by 0.25 (seams
    of light along shared edges, the outline darkened by the back faces); hard visibility is the
    same either way."""
    import trimesh

    from torchperiscope.occluders import load_mesh

    trimesh.creation.box(extents=(0.05, 0.01, 0.05)).apply_translation((0.525, 0.575, 0.325)).export(
        tmp_path / "box.stl"
    )
    box = load_mesh(tmp_path / "box.stl")
    S = torch.tensor([[0.25, 0.0, 0.25]], dtype=torch.float64)
    n, H = 24, 16
    d = 0.18 / H
    xs = 0.62 + (torch.arange(H, dtype=torch.float64) + 0.5) * d
    fine = 0.62 + (torch.arange(H * n, dtype=torch.float64) + 0.5) * d / n
    zs, zfine = 1.16 - xs, 1.16 - fine  # z from 0.54 down to 0.36, the same pitch
    V = box.vertices(torch.zeros(1, 3, dtype=torch.float64))
    facing = box.facing(torch.zeros(1, 3, dtype=torch.float64), V, S)
    ref = visibility(V, S, fine, zfine, 1.03, (d / n, d / n)).reshape(H, n, H, n).mean((1, 3))
    surface = visibility(
        V, S, xs, zs, 1.03, (d, d), mode="soft", width=0.05, groups=box.groups, facing=facing
    )
    faces = visibility(V, S, xs, zs, 1.03, (d, d), mode="soft", width=0.05)
    assert float((surface[0, 0] - ref).abs().max()) < 0.05 < 0.2 < float((faces[0, 0] - ref).abs().max())
    hard = [visibility(V, S, xs, zs, 1.03, (d, d), groups=box.groups, facing=f) for f in (facing, None)]
    torch.testing.assert_close(hard[0], hard[1], rtol=0, atol=0)


def _shoelace(V, S, pitch, depth):
    """Area (pixels) of the one polygon V (1, 1, K, 3)'s shadow from source S (1, 3) on the wall."""
    P = project(V[0, 0], S[0], depth) / pitch
    return float(0.5 * (P[:, 0] * P.roll(-1, 0)[:, 1] - P.roll(-1, 0)[:, 0] * P[:, 1]).sum().abs())


@pytest.mark.parametrize("rotation", [None, (0.0, 0.4, 0.0)])
def test_a_bar_narrower_than_a_pixel_shadows_its_own_area(rotation):
    """D11's 5.5 mm bar on a 40 mm wall pixel (its shadow 0.25 px wide), upright and rolled 0.4 rad
    about y, at four sub-pixel offsets: the soft shadow's area (sum of 1 - v, pixels) against the
    projected polygon's (shoelace). As a parallelogram (``Occluder.edge_pairs``: two strips) within
    0.1 %; as a general polygon (box kernel, Green's theorem) to 1e-9, the box being a partition of
    unity on the pixel grid. (Until 2026-12-17, as a product of its four edge coverages, 1.74 / 1.78
    times too large: each sub-pixel strip covered at least 1/4 of a pixel.)"""
    bar = from_polygons([[[0.0, 0.0, 0.0], [0.0055, 0.0, 0.0], [0.0055, 0.0, 0.2], [0.0, 0.0, 0.2]]])
    assert bar.edge_pairs() == ((2, 3, 0, 1),)
    d, W, H = 0.04, 24, 30  # the shadow and every tail inside
    xs = 0.22 + (torch.arange(W, dtype=torch.float64) + 0.5) * d
    zs = 0.88 - (torch.arange(H, dtype=torch.float64) + 0.5) * d
    S = torch.tensor([[0.25, 0.0, 0.2]], dtype=torch.float64)
    for dx in (0.0, 0.007, 0.013, 0.031):
        p = [0.5 + dx, 0.57, 0.1] if rotation is None else [0.5 + dx, 0.57, 0.1, *rotation]
        V = bar.vertices(torch.tensor([p], dtype=torch.float64))
        exact = _shoelace(V, S, d, 1.03)
        assert 2.2 < exact < 2.3
        for width in (0.25, 1.0):  # the refinement's last width; a coarser one
            kw = dict(mode="soft", width=width)
            paired = float((1 - visibility(V, S, xs, zs, 1.03, (d, d), pairs=bar.edge_pairs(), **kw)).sum())
            box = float((1 - visibility(V, S, xs, zs, 1.03, (d, d), **kw)).sum())
            assert abs(paired / exact - 1) < 1e-3 and abs(box / exact - 1) < 1e-9, (paired, box, exact)


def _box_reference(V, S, xs, zs, side, n=16):
    """Soft shadow under the square box kernel of ``side`` wall pixels (pitch 0.1): the exact hard
    shadow on n x n samples per pixel, averaged over each pixel's box."""
    pitch = 0.1
    off = (torch.arange(side * n, dtype=torch.float64) + 0.5) / n * pitch - side * pitch / 2
    fx = (xs[:, None] + off).flatten()
    fz = (zs[:, None] - off).flatten()
    sh = 1 - visibility(V, S, fx, fz, D, (pitch / n, pitch / n))[0, 0]
    return sh.reshape(len(zs), side * n, len(xs), side * n).mean((1, 3))


def test_general_polygons_are_covered_exactly_by_the_box_kernel():
    """Polygons that are not parallelograms (a regular 32-gon of 3 px radius and of 1.2 px, an
    8-gon, a thin and a sub-pixel triangle, a trapezoid) are covered by the box kernel exactly:
    per pixel within 0.006 of the supersampled box (16 x 16 samples per pixel, its own error), and
    their summed coverage is the shadow's area to 1e-9. (Until 2026-12-18 their coverage was the
    product of edge coverages: the 32-gon of 3 px radius shadowed 66 % of its area at width 0.25 px,
    the 8-gon 91 %.)"""
    import math

    src = torch.zeros(1, 3, dtype=torch.float64)
    xs = (torch.arange(-7, 8, dtype=torch.float64)) * 0.1
    zs = xs.flip(0)

    def ring(k, r):
        return [
            [0.03 + r * math.cos(0.1 + 2 * math.pi * i / k), 0.02 + r * math.sin(0.1 + 2 * math.pi * i / k)]
            for i in range(k)
        ]

    shapes = {
        "32-gon, 3 px": ring(32, 0.3),
        "32-gon, 1.2 px": ring(32, 0.12),
        "8-gon": ring(8, 0.25),
        "thin triangle": [[-0.4, -0.3], [0.45, -0.17], [-0.35, -0.21]],
        "small triangle": [[0.0, 0.0], [0.06, 0.01], [0.02, 0.07]],
        "trapezoid": [[-0.3, -0.2], [0.35, -0.2], [0.2, 0.25], [-0.1, 0.25]],
    }
    for name, xz in shapes.items():
        occ = from_polygons([[[x / 2, 0.5, z / 2] for x, z in xz]])  # y = 0.5 doubles it on the wall
        V = occ.vertices(torch.zeros(1, 3, dtype=torch.float64))
        exact = _shoelace(V, src, 0.1, D)
        for width, side in ((0.25, 2), (0.5, 3)):
            assert box_side(width) == side
            kw = dict(mode="soft", width=width, pairs=occ.edge_pairs())
            soft = 1 - visibility(V, src, xs, zs, D, PIX, **kw)[0, 0]
            ref = _box_reference(V, src, xs, zs, side)
            assert float((soft - ref).abs().max()) < 0.006, (name, width)
            assert abs(float(soft.sum()) / exact - 1) < 1e-9, (name, width)


def test_the_box_kernel_coverage_sums_over_a_surface_and_has_true_gradients():
    """A card cut into two triangles of one surface (``groups``) covers exactly what the card does
    as one general polygon (the shared diagonal's terms cancel), and the coverage's gradient in
    the vertices matches central differences (gradcheck, at a generic pose: it is piecewise
    smooth)."""
    verts = [[0.2, 0.5, 0.2], [0.4, 0.5, 0.2], [0.4, 0.5, 0.4], [0.2, 0.5, 0.4]]
    src = torch.tensor([[0.013, 0.0, 0.021]], dtype=torch.float64)
    zero = torch.zeros(1, 3, dtype=torch.float64)
    one = from_polygons([verts]).vertices(zero)
    two = from_polygons([verts[:3], [verts[0], verts[2], verts[3]]]).vertices(zero)
    for width in (0.05, 0.7):
        a = _vis(one, src, mode="soft", width=width)
        b = _vis(two, src, mode="soft", width=width, groups=[0, 0])
        torch.testing.assert_close(a, b, rtol=0, atol=1e-12)
    tri = torch.tensor([[[[0.21, 0.5, 0.23], [0.43, 0.52, 0.26], [0.27, 0.48, 0.41]]]], dtype=torch.float64)
    xs, zs = XS[3:8], ZS[2:7]

    def f(V):
        return visibility(V, src, xs, zs, D, PIX, mode="soft", width=0.3)

    assert torch.autograd.gradcheck(f, (tri.requires_grad_(),))


def test_visibility_refuses_sources_and_wall_samples_it_cannot_use():
    """Sources on the wall's side of the occluder, NaN sources or wall samples, a 2-D wall axis and
    a zero pixel size are refused by name (before: all-lit answers, or a ZeroDivisionError)."""
    V, S = _square(0.4, 0.4, 0.2), torch.zeros(1, 3, dtype=torch.float64)
    cases = {
        r"sources: expected every source farther from the wall than .* \(y < 0.5\), got y up to 0.9": (
            (V, torch.tensor([[0.5, 0.9, 0.5]], dtype=torch.float64), XS, ZS, PIX)
        ),
        "sources: expected finite values, found 3 NaN": (V, S * float("nan"), XS, ZS, PIX),
        "wall_z: expected finite": (V, S, XS, ZS * float("inf"), PIX),
        r"wall_x: expected shape \(W\), got \(2, 10\)": (V, S, XS.expand(2, -1), ZS, PIX),
        "pixel_size: expected a finite number > 0, got 0": (V, S, XS, ZS, (0.0, 0.1)),
    }
    for match, (v, s, xs, zs, pix) in cases.items():
        with pytest.raises(PeriscopeError, match=match):
            visibility(v, s, xs, zs, D, pix)
    behind = S + torch.tensor([[0.5, 0.49, 0.5]], dtype=torch.float64)  # just farther than the card
    assert float(_vis(V, behind).min()) == 0.0


def test_edge_coverage_is_the_pixel_integral_of_a_logistic_edge():
    """c(s) = int_{-1/2}^{1/2} sigmoid((s + t) / width) dt (midpoint rule, 20001 nodes), c(s) + c(-s) = 1,
    the exact box coverage clamp(s + 1/2, 0, 1) as width -> 0, finite gradients far outside."""
    s = torch.linspace(-4, 4, 81, dtype=torch.float64)
    t = (torch.arange(20001, dtype=torch.float64) + 0.5) / 20001 - 0.5
    for width in (0.05, 0.3, 1.0, 3.0):
        ref = torch.sigmoid((s[:, None] + t[None]) / width).mean(1)
        torch.testing.assert_close(edge_coverage(s, width), ref, atol=1e-9, rtol=0)
        torch.testing.assert_close(edge_coverage(s, width) + edge_coverage(-s, width), torch.ones_like(s))
    torch.testing.assert_close(edge_coverage(s, 1e-4), (s + 0.5).clamp(0, 1), atol=1e-4, rtol=0)
    x = torch.tensor([-1e4, -50.0, 0.2, 60.0], dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda v: edge_coverage(v, 0.25), (x,))
    edge_coverage(x, 0.01).sum().backward()
    assert bool(torch.isfinite(x.grad).all())
    for width in (0.0, -0.3, float("nan")):
        with pytest.raises(PeriscopeError, match="width: expected a finite number > 0"):
            edge_coverage(s, width)


def test_a_closed_mesh_with_caps_and_quads_takes_one_kernel(tmp_path):
    """A closed 16-sided cylinder (two 16-gon caps, 16 side quads, one surface, back faces culled):
    every polygon takes the box kernel (``takes_box_kernel``), so the shared edges of caps and
    sides cancel: per pixel within 0.021 of the supersampled box (24 x 24 samples per pixel: its
    own error), and the same shadow area at every width. (With the quads as logistic strips beside
    box-kernel caps:
    0.07 off, and 0.7 % of the area lost at 0.5 px.)"""
    import trimesh

    from torchperiscope.visibility import takes_box_kernel

    mesh = trimesh.creation.cylinder(0.02, 0.05, sections=16)
    mesh.apply_translation((0.525, 0.575, 0.325)).export(tmp_path / "can.stl")
    can = load_mesh(tmp_path / "can.stl")
    assert can.n_faces == 18 and takes_box_kernel(can.edge_pairs(), can.sides(), 18, 16)
    S = torch.tensor([[0.25, 0.0, 0.25]], dtype=torch.float64)
    H, n = 16, 24
    pitch = 0.18 / H
    xs = 0.62 + (torch.arange(H, dtype=torch.float64) + 0.5) * pitch
    zs = 1.16 - xs
    zero = torch.zeros(1, 3, dtype=torch.float64)
    V = can.vertices(zero)
    surface = dict(groups=can.groups, facing=can.facing(zero, V, S))
    areas = []
    for width in (0.05, 0.25, 0.5):
        side = box_side(width)
        off = (torch.arange(side * n, dtype=torch.float64) + 0.5) / n * pitch - side * pitch / 2
        fx, fz = (xs[:, None] + off).flatten(), (zs[:, None] - off).flatten()
        fine = 1 - visibility(V, S, fx, fz, 1.03, (pitch / n, pitch / n), **surface)[0, 0]
        ref = fine.reshape(H, side * n, H, side * n).mean((1, 3))
        kw = dict(mode="soft", width=width, pairs=can.edge_pairs(), sides=can.sides(), **surface)
        soft = 1 - visibility(V, S, xs, zs, 1.03, (pitch, pitch), **kw)[0, 0]
        assert float((soft - ref).abs().max()) < 0.021, width
        areas.append(float(soft.sum()))
    assert max(areas) - min(areas) < 1e-9 * areas[0], areas
