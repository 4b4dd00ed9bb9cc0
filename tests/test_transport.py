"""Transport A(theta): reference cross-check, physics, gradients, adjoint, precision, bad input."""

import json

import numpy as np
import pytest
import torch
from _setups import SHARED, d11, pose
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from torchperiscope._checks import PeriscopeError
from torchperiscope.geometry import Geometry, Quadrature, ScenePlane, Wall, area_resample, grid_quadrature
from torchperiscope.occluders import card, card_with_bar, chair, load_mesh
from torchperiscope.transport import (
    Transport,
    expsum_inverse_square,
    render,
    render_adjoint,
    transport_matrix,
    transport_operator,
)
from torchperiscope.visibility import shadow as visibility_shadow
from torchperiscope.visibility import visibility

REF = SHARED / "reference" / "transport"


@pytest.mark.parametrize(
    "fname,occ", [("d11_card_bar_n63_nd2.npz", card_with_bar), ("chair_n63_nd2.npz", chair)]
)
@pytest.mark.parametrize("separable", [True, False])
def test_matches_reference_matrices(fname, occ, separable):
    if not (REF / fname).exists():
        pytest.skip(f"reference file not found: {REF / fname}")
    d = np.load(REF / fname)
    meta = json.loads(str(d["meta"]))
    (x0, z0), s, n = meta["fov_lower_left_xz"], meta["fov_size"], meta["n"]
    g = Geometry(
        ScenePlane((0.016, 0.429), (0.133, 0.4445), (29, 36)), Wall(1.03, (x0, x0 + s), (z0, z0 + s), (n, n))
    )
    r, c = np.meshgrid(np.arange(29), np.arange(36), indexing="ij")
    pts = torch.from_numpy(d["light_points"])[(c * 29 + r).reshape(-1)]  # file column j = c * 29 + r
    if separable:  # the file's 2 x 2 sources are x-major; reorder z-major to declare the grid
        quad = Quadrature(pts[:, [0, 2, 1, 3]], torch.ones(pts.shape[:2], dtype=torch.float64), (2, 2))
    else:
        quad = Quadrature.from_points(pts)
    wall = (torch.from_numpy(d["wall_x"]), torch.from_numpy(d["wall_z"][::-1].copy()))
    A = transport_matrix(g, occ(0.075), pose(*meta["occluder_lower_left"]), quadrature=quad, wall=wall)[0]
    ref = torch.from_numpy(d["A"]).double().reshape(n, n, 36, 29).permute(1, 0, 3, 2).reshape(n * n, 29 * 36)
    assert float((A - ref).norm() / ref.norm()) <= 1e-3
    # the preset meshes are the published parts
    V = occ(0.075).vertices(pose(*meta["occluder_lower_left"]))[0].numpy()
    ours = sorted(map(tuple, np.round(V.reshape(-1, 3), 6)))
    theirs = sorted(map(tuple, np.round(d["occluder_parts"].reshape(-1, 3), 6)))
    assert set(ours) == set(theirs)


def test_expsum_accuracy():
    t, c = expsum_inverse_square(2.5, 1e-10)
    x = np.linspace(1, 2.5, 10001)
    assert np.abs((c * np.exp(-np.outer(x, t))).sum(1) * x * x - 1).max() <= 1e-10
    assert (c > 0).all()


def test_unoccluded_column_is_closed_form_irradiance():
    g = d11()
    q = grid_quadrature(g.scene, 3)
    A0 = transport_matrix(g, None, None, quadrature=3, dtype=torch.float64)[0]
    xs, zs = g.wall.grid()
    Z, X = torch.meshgrid(zs, xs, indexing="ij")
    for n in (0, 17, g.N - 1):
        s = q.points[n]
        r2 = g.depth**2 + (X.reshape(-1, 1) - s[:, 0]) ** 2 + (Z.reshape(-1, 1) - s[:, 2]) ** 2
        expected = (q.weights[n] * g.depth**2 / r2**2).sum(1)
        torch.testing.assert_close(A0[:, n], expected, rtol=1e-9, atol=0)


def test_shadow_lands_by_similar_triangles():
    """One source, a card: the dark wall pixels are the card scaled by D / y_card from the source."""
    g = Geometry(
        ScenePlane((0.20, 0.22), (0.20, 0.22), (1, 1)), Wall(1.0, (0.0, 1.0), (0.0, 1.0), (101, 101))
    )
    quad = Quadrature.from_points(torch.tensor([[[0.21, 0.0, 0.21]]], dtype=torch.float64))
    A = transport_matrix(g, card(0.1), pose(0.3, 0.5, 0.3), quadrature=quad)[0, :, 0].reshape(101, 101)
    xs, zs = g.wall.grid()
    # similar triangles: wall coordinate = s + (c - s) * D / y_c, with D / y_c = 2
    lo_x, hi_x = 0.21 + (0.3 - 0.21) * 2, 0.21 + (0.4 - 0.21) * 2
    lo_z, hi_z = 0.21 + (0.3 - 0.21) * 2, 0.21 + (0.4 - 0.21) * 2
    dark = A == 0
    expect = ((zs >= lo_z) & (zs <= hi_z))[:, None] & ((xs >= lo_x) & (xs <= hi_x))[None, :]
    assert int(expect.sum()) == 21 * 21  # 0.2 m at 0.0099 m pixels
    assert torch.equal(dark, expect)


def test_occluder_only_removes_light():
    g = d11()
    A0 = transport_matrix(g, None, None, quadrature=3, dtype=torch.float64)
    for occ, p in [(card_with_bar(), pose(0.475, 0.57, 0.214)), (chair(), pose(0.52, 0.6, 0.23))]:
        A = transport_matrix(g, occ, p, quadrature=3)
        assert bool((A >= 0).all()) and bool((A <= A0 * (1 + 1e-9)).all())
        assert float((A0 - A).sum()) > 0.01 * float(A0.sum())


@pytest.mark.parametrize("soft", [False, True])
def test_mirror_symmetric_setup_gives_mirror_symmetric_A(soft):
    # scene and wall centred on x = 0.5, card centred too: A is symmetric under x -> 1 - x
    g = Geometry(ScenePlane((0.3, 0.7), (0.1, 0.4), (5, 7)), Wall(1.0, (0.25, 0.75), (0.05, 0.45), (11, 13)))
    kw = dict(quadrature=3, visibility="soft" if soft else "hard", width=0.7)
    A = transport_matrix(g, card(0.1), pose(0.45, 0.5, 0.2), **kw)[0].reshape(11, 13, 5, 7)
    torch.testing.assert_close(A, A.flip(1).flip(3), rtol=1e-9, atol=1e-12)
    B = transport_matrix(g, card(0.1), pose(0.45, 0.5, 0.2, 0.0, 0.0, 0.0), **kw)[0].reshape(
        11, 13, 5, 7
    )  # general path
    torch.testing.assert_close(B, B.flip(1).flip(3), rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("mode", ["hard", "soft"])
def test_separable_and_general_paths_agree(mode):
    g = d11((6, 5), (17, 15))
    p3 = pose(0.47, 0.55, 0.2)
    p6 = torch.cat([p3, torch.zeros(1, 3, dtype=torch.float64)], 1)  # rotation => general path
    for occ in (card(0.06), card_with_bar(0.075)):
        a = transport_matrix(g, occ, p3, quadrature=3, visibility=mode)
        b = transport_matrix(g, occ, p6, quadrature=3, visibility=mode)
        assert float((a - b).norm() / a.norm()) < 1e-8


def test_soft_tends_to_pixel_area_coverage():
    """Soft visibility is the shadow integrated over each wall pixel: as width -> 0 it tends to the
    pixel-area average of the hard shadow (reference: hard visibility on a k-times finer wall, binned;
    its own error falls like 1/k), not to the pixel-centre sample that ``hard`` is."""
    g = d11((5, 5), (21, 19))
    p = pose(0.4712, 0.5533, 0.2011)  # generic: no pixel centre on an edge
    occ, N = card(0.06), 25
    free = transport_matrix(g, None, None, quadrature=2)[0]

    def binned(k):  # the shadowed fraction area-averaged over each pixel, times the centre kernel
        gf = g.with_resolution(wall=(21 * k, 19 * k))
        hf = transport_matrix(gf, occ, p, quadrature=2)[0].T.reshape(N, 1, 21 * k, 19 * k)
        ff = transport_matrix(gf, None, None, quadrature=2)[0].T.reshape(N, 1, 21 * k, 19 * k)
        return (area_resample(hf, (21, 19)) / area_resample(ff, (21, 19))).reshape(N, -1).T * free

    ref9, ref27 = binned(9), binned(27)
    hard = transport_matrix(g, occ, p, quadrature=2)[0]
    errs = [float((transport_matrix(g, occ, p, quadrature=2, visibility="soft", width=w)[0] - ref27).norm()
                  / ref27.norm()) for w in (1.0, 0.1, 0.01, 0.001)]
    assert errs[0] > errs[1] > errs[2] and errs[3] < 1.01 * errs[2]  # down to the reference floor
    assert errs[3] < 2e-3  # the reference's own error at k = 27 (1.5e-3)
    soft = transport_matrix(g, occ, p, quadrature=2, visibility="soft", width=1e-3)[0]
    assert float((soft - ref9).norm()) > 2.5 * float((soft - ref27).norm())  # converging to the area average
    assert float((hard - ref27).norm() / ref27.norm()) > 10 * errs[3]


def _dense_reference(g, occ, theta, mode, width, emitter, q=2):
    """A(theta) (B, M, N) from the dense (unwindowed) visibility of every source at every pixel."""
    quad = grid_quadrature(g.scene, q)
    xs, zs = g.wall.grid()
    src = quad.points.reshape(-1, 3)  # (N S, 3)
    V = occ.vertices(theta)
    facing = occ.facing(theta, V, src)
    surface = dict(groups=occ.groups, facing=facing, pairs=occ.edge_pairs(), sides=occ.sides())
    vis = visibility(V, src, xs, zs, g.depth, g.wall.pixel_size, mode=mode, width=width, **surface)
    D2 = g.depth**2
    dx2 = (xs[None, None, :] - src[:, 0, None, None]) ** 2  # (N S, 1, W)
    dz2 = (zs[None, :, None] - src[:, 2, None, None]) ** 2  # (N S, H, 1)
    k = D2 / (D2 + dx2 + dz2) ** 2
    k = k * (D2 / (D2 + dx2)) ** (emitter[0] / 2) * (D2 / (D2 + dz2)) ** (emitter[1] / 2)
    A = torch.einsum("ns,bnshw->bhwn", quad.weights, (k * vis).reshape(-1, *quad.weights.shape, *k.shape[1:]))
    return A.reshape(theta.shape[0], g.M, g.N)


@pytest.mark.parametrize("mode,width", [("hard", 1.0), ("soft", 3.0), ("soft", 0.4)])
def test_axis_parallel_edges_match_the_general_evaluation(mode, width, monkeypatch):
    """Translation poses evaluate the chair's axis-parallel shadow edges in 1-D (its rectangles as
    a product X(u) Z(v)): the same A and pose gradient as the general edge path (the same pose with
    a zero rotation); a rotated pose takes the general path. Both equal the dense (unwindowed)
    visibility; hard shadows, evaluated by scanlines (``transport._hard_window_shadow``), too.
    (Before the seat's antiparallel edges were paired, a seat plate seen nearly edge-on
    cast product-of-edges tails along its edges' lines, up to ~9 % of an entry at 0.4 px, that
    the window dropped.)"""
    import torchperiscope.transport as tr

    seen = []
    monkeypatch.setattr(tr, "shadow", lambda *a, **k: seen.append(a[5]) or visibility_shadow(*a, **k))
    g = Geometry(  # small enough that no op is split over threads (slow on a shared machine)
        ScenePlane((0.021, 0.429), (0.136, 0.4445), (3, 5)),
        Wall(1.03, (0.543, 0.944), (0.064, 0.465), (13, 11)),
    )
    kw = dict(quadrature=2, visibility=mode, width=width, emitter=(1, 18))
    p3 = torch.tensor([[0.52, 0.60, 0.23], [0.4712, 0.5533, 0.2011]], dtype=torch.float64, requires_grad=True)
    p6 = torch.cat([p3, torch.zeros(2, 3, dtype=torch.float64)], 1)
    fast, general = transport_matrix(g, chair(), p3, **kw), transport_matrix(g, chair(), p6, **kw)
    if mode == "soft":  # hard shadows take the scanlines for any pose (no per-edge evaluation)
        assert seen[0] == chair().edge_axes() and seen[1] is None
    scale = float(general.detach().max())
    torch.testing.assert_close(fast, general, rtol=1e-12, atol=1e-14 * scale)
    if mode == "soft":
        wts = torch.rand(2, g.M, g.N, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
        (g_fast,) = torch.autograd.grad((fast * wts).sum(), p3)
        (g_general,) = torch.autograd.grad((general * wts).sum(), p3)
        assert float(g_fast.abs().min()) > 0
        torch.testing.assert_close(g_fast, g_general, rtol=1e-10, atol=0)
    rot = torch.tensor([[0.52, 0.60, 0.23, 0.05, -0.1, 0.2]], dtype=torch.float64)
    seen.clear()
    A = transport_matrix(g, chair(), rot, **kw)
    assert seen == ([None] if mode == "soft" else [])
    for pose_, A_ in ((p3.detach(), fast.detach()), (rot, A)):
        dense = _dense_reference(g, chair(), pose_, mode, width, (1, 18))
        torch.testing.assert_close(A_, dense, rtol=0, atol=1e-9 * scale)


def test_a_triangulated_mesh_takes_the_box_kernel_in_the_transport(tmp_path):
    """A closed icosphere (20 triangles: the box kernel, one surface, back faces culled), moved and
    rotated, and an 8-sided can, moved: the windowed, band-limited general path equals the dense
    visibility of every source at every pixel, soft at 0.25, 0.4 and 3 px (box sides 2, 3, 19: the
    widened one-pixel coverage box-filtered, shifted by half a pixel for the even side) and hard."""
    import trimesh

    trimesh.creation.icosphere(0, 0.06).export(tmp_path / "ico.stl")
    occ = load_mesh(tmp_path / "ico.stl")
    assert occ.n_faces == 20 and occ.normals is not None and len(set(occ.groups.tolist())) == 1
    scene = ScenePlane((0.021, 0.429), (0.136, 0.4445), (3, 4))
    g = Geometry(scene, Wall(1.03, (0.543, 0.944), (0.064, 0.465), (13, 11)))
    theta = torch.tensor([[0.47, 0.55, 0.2, 0.3, -0.2, 0.1]], dtype=torch.float64)
    # and an 8-sided can under a translation: its vertical side edges skipped (they add nothing)
    trimesh.creation.cylinder(0.04, 0.08, sections=8).export(tmp_path / "can.stl")
    can = load_mesh(tmp_path / "can.stl")
    assert "u" in {a for row in can.edge_axes() for a in row}
    for occ_, theta_ in ((occ, theta), (can, theta[:, :3])):
        for mode, width in (("soft", 0.25), ("soft", 0.4), ("soft", 3.0), ("hard", 1.0)):
            A = transport_matrix(g, occ_, theta_, quadrature=2, visibility=mode, width=width)
            dense = _dense_reference(g, occ_, theta_, mode, width, (0, 0))
            scale = float(dense.abs().max())
            torch.testing.assert_close(A, dense, rtol=0, atol=1e-9 * scale)
            assert float((A - transport_matrix(g, None, None, quadrature=2)).abs().max()) > 0.02 * scale


@pytest.mark.parametrize(
    "occ,p",
    [
        (card(0.06), [0.47, 0.55, 0.2]),
        (chair(0.06), [0.47, 0.55, 0.2]),  # the 1-D (axis-parallel) edges
        (chair(0.06), [0.47, 0.55, 0.2, 0.05, -0.1, 0.2]),
        ("box", [0.47, 0.55, 0.2, 0.05, -0.1, 0.2]),  # one surface, back faces culled
        ("ico", [0.47, 0.55, 0.2, 0.05, -0.1, 0.2]),  # triangles: the box kernel
    ],
)
def test_gradcheck_soft_transport(occ, p, tmp_path):
    if occ in ("box", "ico"):
        import trimesh

        ico = trimesh.creation.icosphere(0, 0.02)
        mesh = trimesh.creation.box(extents=(0.04, 0.02, 0.04)) if occ == "box" else ico
        mesh.export(tmp_path / "m.stl")
        occ = load_mesh(tmp_path / "m.stl")
        assert occ.normals is not None
    g = d11((3, 2), (5, 4))
    theta = torch.tensor([p], dtype=torch.float64, requires_grad=True)
    fn = lambda t: transport_matrix(g, occ, t, quadrature=2, visibility="soft", width=1.5)  # noqa: E731
    assert torch.autograd.gradcheck(fn, (theta,), eps=1e-7, atol=1e-8, rtol=1e-4, fast_mode=True)


def test_kronecker_matrix_backward_and_forward_mode(gen):
    """The separable build's own backward and jvp: gradcheck in both modes on positive factors
    (blocks of 2 wall rows), and forward-mode through the pose equal
    to reverse mode at the D11 card's penumbra."""
    from torchperiscope.transport import _KroneckerMatrix

    Fz = torch.rand(2, 3, 17, 3, generator=gen, dtype=torch.float64, requires_grad=True)
    Ex = torch.rand(2, 3, 4, 2, generator=gen, dtype=torch.float64, requires_grad=True)
    A = _KroneckerMatrix.apply(Fz, Ex)
    ref = torch.einsum("blzr,blxc->bzxrc", Fz, Ex).reshape(2, 17 * 4, 3 * 2)
    torch.testing.assert_close(A, ref, rtol=1e-14, atol=0)
    assert torch.autograd.gradcheck(_KroneckerMatrix.apply, (Fz, Ex), check_forward_ad=True, fast_mode=True)

    g = d11((4, 5), (12, 10))
    occ = card_with_bar(0.075)
    theta = pose(0.475, 0.57, 0.214)
    fn = lambda t: transport_matrix(g, occ, t, quadrature=2, visibility="soft", width=1.0)  # noqa: E731
    v = torch.tensor([[0.3, -0.5, 0.8]], dtype=torch.float64)
    _, forward = torch.func.jvp(fn, (theta,), (v,))
    w = torch.randn(1, 120, 20, generator=gen, dtype=torch.float64)
    t = theta.clone().requires_grad_(True)
    (reverse,) = torch.autograd.grad((fn(t) * w).sum(), t)
    torch.testing.assert_close((forward * w).sum(), (reverse * v).sum(), rtol=1e-10, atol=0)
    assert float(forward.abs().max()) > 0


def test_gradient_matches_finite_differences_at_realistic_size(gen):
    g = d11((29, 36), (126, 126))
    occ = card_with_bar(0.075)
    truth = pose(0.475, 0.570, 0.214)
    f = torch.rand(1, 1, 29, 36, generator=gen, dtype=torch.float64)
    y = render(f, g, occ, truth, quadrature=2)
    theta0 = pose(0.478, 0.566, 0.217)

    def loss(t):
        return 0.5 * ((render(f, g, occ, t, quadrature=2, visibility="soft", width=1.0) - y) ** 2).sum()

    th = theta0.clone().requires_grad_(True)
    (grad,) = torch.autograd.grad(loss(th), th)
    h = 1e-6
    fd = torch.stack(
        [(loss(theta0 + h * e) - loss(theta0 - h * e)) / (2 * h) for e in torch.eye(3, dtype=torch.float64)]
    )
    torch.testing.assert_close(grad[0], fd, rtol=1e-4, atol=1e-4 * float(fd.abs().max()))


def test_gradient_nonzero_near_shadow_edges():
    """Moving the card changes the loss whenever a shadow edge lies within a few widths of a pixel."""
    g = d11((3, 3), (15, 15))
    f = torch.ones(1, 1, 3, 3, dtype=torch.float64)
    for dx in np.linspace(0, 0.03, 7):
        th = pose(0.45 + dx, 0.55, 0.2).requires_grad_(True)
        y = render(f, g, card(0.06), th, quadrature=1, visibility="soft", width=1.0)
        (gr,) = torch.autograd.grad(y.sum(), th)
        assert float(gr[0, 0].abs()) > 1e-6 * float(y.detach().sum())


@pytest.mark.parametrize("occ,p", [(card_with_bar(), [0.475, 0.57, 0.214]), (chair(), [0.52, 0.6, 0.23])])
def test_render_adjoint(occ, p, gen):
    g = d11((7, 9), (13, 11))
    th = torch.tensor([p], dtype=torch.float64)
    x = torch.rand(2, 3, 7, 9, generator=gen, dtype=torch.float64)
    y = torch.rand(2, 3, 13, 11, generator=gen, dtype=torch.float64)
    Ax, Aty = render(x, g, occ, th, quadrature=2), render_adjoint(y, g, occ, th, quadrature=2)
    lhs, rhs = float((Ax * y).sum()), float((x * Aty).sum())
    assert abs(lhs - rhs) <= 1e-10 * float(Ax.norm() * y.norm())
    # autograd's gradient of 0.5 |A x|^2 is A^T A x
    xr = x.clone().requires_grad_(True)
    (gx,) = torch.autograd.grad(0.5 * (render(xr, g, occ, th, quadrature=2) ** 2).sum(), xr)
    torch.testing.assert_close(gx, render_adjoint(Ax, g, occ, th, quadrature=2), rtol=1e-10, atol=0)
    # render equals the matrix product
    A = transport_matrix(g, occ, th, quadrature=2)[0]
    torch.testing.assert_close(Ax.flatten(-2), x.flatten(-2) @ A.T, rtol=1e-10, atol=1e-14)


@pytest.mark.parametrize(
    "occ,p",
    [
        (card(0.05), [[0.52, 0.57, 0.30]]),
        (card_with_bar(), [[0.475, 0.57, 0.214], [0.5, 0.6, 0.25]]),  # two poses: batch (2, 1)
        (chair(), [[0.52, 0.6, 0.23]]),  # general path: the dense matrix
    ],
)
def test_transport_operator_equals_the_matrix(occ, p, gen):
    g = d11((29, 36), (63, 63))
    th = torch.tensor(p, dtype=torch.float64)
    A = transport_matrix(g, occ, th, quadrature=2)
    op = transport_operator(g, occ, th, quadrature=2)
    x = torch.rand(len(p), 3, 29, 36, generator=gen, dtype=torch.float64)
    ref = (A[:, None] @ x.flatten(-2)[..., None]).reshape(len(p), 3, 63, 63)
    torch.testing.assert_close(op.apply(x), ref, rtol=1e-9, atol=1e-9 * float(ref.abs().max()))
    assert op.batch_shape == (() if len(p) == 1 else (len(p), 1))
    if occ.name != "chair":  # separable: few terms (float64 epsilon), and the module method agrees
        assert type(op).__name__ == "KroneckerSum" and op.n_terms <= 24
        T = Transport(g, occ, quadrature=2, dtype=torch.float64)
        torch.testing.assert_close(T.operator(th).apply(x), op.apply(x), rtol=1e-12, atol=0)
        # float32 compresses to float32 epsilon: fewer terms, same operator to ~1e-6
        op32 = transport_operator(g, occ, th.float(), quadrature=2)
        assert op32.n_terms < op.n_terms
        assert float((op32.apply(x.float()).double() - ref).norm() / ref.norm()) < 2e-6


def test_transport_operator_passes_gradients_to_the_pose(gen):
    g = d11((7, 9), (13, 11))
    x = torch.rand(1, 3, 7, 9, generator=gen, dtype=torch.float64)
    y = torch.rand(1, 3, 13, 11, generator=gen, dtype=torch.float64)
    kw = dict(quadrature=2, visibility="soft", width=1.0)

    def grad(build):
        th = pose(0.5, 0.57, 0.28).requires_grad_(True)
        return torch.autograd.grad((build(th) * y).sum(), th)[0]

    via_op = grad(lambda th: transport_operator(g, card(0.05), th, **kw).apply(x))
    via_matrix = grad(lambda th: render(x, g, card(0.05), th, **kw))
    assert float(via_op.abs().max()) > 0
    torch.testing.assert_close(via_op, via_matrix, rtol=1e-10, atol=1e-12)


def test_float32_matches_float64():
    g = d11((29, 36), (63, 63))
    for occ, p in [(card_with_bar(), [0.475, 0.57, 0.214]), (chair(), [0.52, 0.6, 0.23])]:
        a64 = transport_matrix(g, occ, torch.tensor([p], dtype=torch.float64), quadrature=2)
        a32 = transport_matrix(g, occ, torch.tensor([p], dtype=torch.float32), quadrature=2)
        assert a32.dtype == torch.float32
        assert float((a32.double() - a64).norm() / a64.norm()) <= 1e-5


def test_batched_poses_equal_looped():
    g = d11()
    P = torch.tensor([[0.45, 0.55, 0.2], [0.5, 0.6, 0.25], [0.42, 0.5, 0.18]], dtype=torch.float64)
    A = transport_matrix(g, card_with_bar(), P, quadrature=2)
    for b in range(3):
        torch.testing.assert_close(A[b], transport_matrix(g, card_with_bar(), P[b : b + 1], quadrature=2)[0])


def test_emitter_profile_multiplies_by_cosines():
    g = d11((3, 4), (5, 6))
    q = grid_quadrature(g.scene, 1)
    A = transport_matrix(g, None, None, quadrature=1, emitter=(1, 18), dtype=torch.float64)[0]
    A0 = transport_matrix(g, None, None, quadrature=1, dtype=torch.float64)[0]
    xs, zs = g.wall.grid()
    Z, X = torch.meshgrid(zs, xs, indexing="ij")
    s = q.points[:, 0]
    D = g.depth
    ch = D / torch.sqrt(D**2 + (X.reshape(-1, 1) - s[:, 0]) ** 2)
    cv = D / torch.sqrt(D**2 + (Z.reshape(-1, 1) - s[:, 2]) ** 2)
    torch.testing.assert_close(A, A0 * ch * cv**18, rtol=1e-9, atol=0)


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    depth=st.floats(0.3, 3.0),
    sx=st.floats(-1, 1),
    sw=st.floats(0.05, 1.0),
    wx=st.floats(-1, 1),
    ww=st.floats(0.05, 1.0),
    fy=st.floats(0.05, 0.95),
    size=st.floats(0.005, 0.3),
    fx=st.floats(-1, 1),
    fz=st.floats(-0.5, 1),
    rot=st.lists(st.floats(-3, 3), min_size=3, max_size=3),
    width=st.floats(0.05, 5),
)
def test_no_nan_for_random_valid_setups(depth, sx, sw, wx, ww, fy, size, fx, fz, rot, width):
    g = Geometry(ScenePlane((sx, sx + sw), (0.0, sw), (3, 4)), Wall(depth, (wx, wx + ww), (0.0, ww), (6, 5)))
    occ = chair(size) if size > 0.1 else card(size)
    # keep every vertex strictly between the planes: put the reference mid-depth, small enough mesh
    y = fy * depth
    margin = 1.5 * size
    if not (margin < y < depth - margin):
        y = depth / 2
        if not margin < y:
            return
    for p in (
        torch.tensor([[fx, y, fz]], dtype=torch.float64),
        torch.tensor([[fx, y, fz, *rot]], dtype=torch.float64),
    ):
        p.requires_grad_(True)
        try:
            A = transport_matrix(g, occ, p, quadrature=2, visibility="soft", width=width)
        except PeriscopeError:  # a rotation may push a vertex out of the slab: a clear error is fine
            continue
        (gr,) = torch.autograd.grad(A.sum(), p)
        assert bool(torch.isfinite(A).all()) and bool(torch.isfinite(gr).all())
        assert bool((A >= 0).all())


def test_render_is_linear_on_both_paths(gen):
    """A signed scene (an adjoint test's, a solver's difference) renders to A @ f exactly: no clamp
    on the general path's image."""
    g = d11((5, 6), (9, 8))
    f = torch.randn(1, 2, 5, 6, generator=gen, dtype=torch.float64)
    for occ, p in ((card_with_bar(), pose(0.475, 0.57, 0.214)), (chair(), pose(0.52, 0.6, 0.23))):
        A = transport_matrix(g, occ, p, quadrature=2)
        y = render(f, g, occ, p, quadrature=2)
        atol = 1e-12 * float(A.max())
        torch.testing.assert_close(y.flatten(-2), f.flatten(-2) @ A.mT, rtol=1e-9, atol=atol)
        torch.testing.assert_close(render(-f, g, occ, p, quadrature=2), -y, rtol=1e-12, atol=0)


def test_transport_module_follows_to_and_double(gen):
    """``Transport`` has no parameters; ``.double()`` / ``.to(dtype)`` rebuild its setup, so it then
    computes in float64 as a float64 module does (not in its constructor's float32)."""
    g, p = d11(), pose(0.5, 0.5, 0.2)
    x = torch.rand(2, 3, 7, 9, generator=gen, dtype=torch.float64)
    T = Transport(g, card(0.05), quadrature=2).double()
    ref = Transport(g, card(0.05), quadrature=2, dtype=torch.float64)
    assert T.dtype == torch.float64 and T(x, p).dtype == torch.float64
    torch.testing.assert_close(T(x, p), ref(x, p), rtol=1e-14, atol=0)
    T.to(torch.float32)
    assert T(x, p).dtype == torch.float32
    with pytest.raises(PeriscopeError, match="expected torch.float32 or torch.float64, got torch.float16"):
        T.half()


def test_transport_module_matches_functional(gen):
    g = d11()
    T = Transport(g, card_with_bar(), quadrature=2, dtype=torch.float64)
    p = pose(0.475, 0.57, 0.214)
    torch.testing.assert_close(T.matrix(p), transport_matrix(g, card_with_bar(), p, quadrature=2))
    x = torch.rand(1, 3, 7, 9, generator=gen, dtype=torch.float64)
    torch.testing.assert_close(T(x, p), render(x, g, card_with_bar(), p, quadrature=2))
    assert "sources/patch=4" in repr(T)


@pytest.mark.parametrize(
    "make,match",
    [
        (lambda: transport_matrix(d11(), card(0.05), pose(0.5, 1.2, 0.2)), "behind the wall"),
        (lambda: transport_matrix(d11(), card(0.05), pose(0.5, -0.1, 0.2)), "in front of the scene plane"),
        (lambda: transport_matrix(d11(), card(0.05), pose(0.5, float("nan"), 0.2)), "pose: expected finite"),
        (lambda: transport_matrix(d11(), card(0.05), torch.zeros(2, 4)), r"pose: expected shape \(B, 3\)"),
        (lambda: transport_matrix(d11(), card(0.05), None), "pose: required"),
        (lambda: Wall(1.0, (0.5, 0.5), (0.0, 0.4)), r"wall.x: expected finite \[lo, hi\]"),
        (lambda: Wall(-1.0, (0.0, 0.5), (0.0, 0.4)), "wall.depth"),
        (lambda: ScenePlane((0, 1), (0, 1), (0, 3)), "scene.resolution"),
        (lambda: transport_matrix(d11(), card(0.05), pose(0.5, 0.5, 0.2), visibility="fuzzy"), "visibility"),
        (lambda: transport_matrix(d11(), card(0.05), pose(0.5, 0.5, 0.2), emitter=(-1, 0)), "emitter"),
        (
            lambda: render(torch.zeros(1, 3, 4, 4), d11(), card(0.05), pose(0.5, 0.5, 0.2)),
            r"scene: expected shape",
        ),
        (lambda: render(torch.full((1, 1, 7, 9), float("inf")), d11(), None, None), "scene: expected finite"),
        (  # shape inference on the meta device: refused by name, not torch's .item() error
            lambda: render(torch.ones(1, 1, 7, 9, device="meta"), d11(), card(0.05), pose(0.5, 0.5, 0.2)),
            "scene: a tensor on the meta device holds no values",
        ),
        (
            lambda: transport_matrix(d11(), card(0.05), pose(0.5, 0.5, 0.2).to("meta")),
            "pose: a tensor on the meta device",
        ),
        (lambda: card(0.0), "occluder.size"),
        (lambda: transport_matrix(d11(), card(0.05), torch.zeros(0, 3)), "pose: expected shape"),
        (lambda: transport_matrix(d11(), card(0.05), pose(0.5, 0.5, 0.2), dtype=torch.int64), "dtype"),
        (lambda: Transport(d11(), card(0.05), dtype=torch.int32), "dtype: expected torch.float32 or"),
        # half precision: a transport matrix 50 % off, silently (refused instead)
        (lambda: transport_matrix(d11(), card(0.05), pose(0.5, 0.5, 0.2).half()), "pose: expected torch"),
        (lambda: render(torch.ones(1, 1, 7, 9).bfloat16(), d11(), None, None), "scene: expected torch.f"),
        (lambda: render(torch.ones(1, 1, 7, 9), d11(), None, None, dtype=torch.int32), "dtype: expected"),
        (lambda: render(torch.ones(1, 1, 7, 9, dtype=torch.cfloat), d11(), None, None), "scene: expected t"),
        (lambda: render(np.ones((1, 1, 7, 9)), d11(), None, None), "scene: expected a torch.Tensor"),
        (  # a scene of batch 1 with three poses
            lambda: render(torch.ones(1, 1, 7, 9), d11(), card(0.05), torch.tensor([[0.5, 0.5, 0.2]] * 3)),
            r"pose: expected batch 1 \(the scene batch\), got 3",
        ),
        (
            lambda: Transport(d11(), card(0.05))(torch.full((1, 1, 7, 9), float("nan")), pose(0.5, 0.5, 0.2)),
            "scene: expected finite",
        ),
        (
            lambda: Transport(d11(), card(0.05)).adjoint(
                torch.full((1, 1, 13, 11), float("inf")), pose(0.5, 0.5, 0.2)
            ),
            "photo: expected finite",
        ),
        (
            lambda: Transport(d11(), card(0.05)).matrix(pose(0.5, 0.5, 0.2), visibility="soft", width=0),
            "width",
        ),
        (  # one wall row: no pixel size to integrate the shadow edges over
            lambda: transport_matrix(
                d11((7, 9), (1, 8)),
                card(0.05),
                pose(0.5, 0.5, 0.2),
                wall=(torch.linspace(0.55, 0.9, 8), [0.3]),
            ),
            "wall z samples: expected at least 2",
        ),
        (
            lambda: transport_matrix(
                d11((7, 9), (9, 8)),
                card(0.05),
                pose(0.5, 0.5, 0.2),
                wall=(torch.full((8,), 0.7), torch.linspace(0.45, 0.05, 9)),
            ),
            "wall x samples: expected at least 2, strictly increasing",
        ),
    ],
)
def test_bad_input_raises_clear_errors(make, match):
    with pytest.raises(PeriscopeError, match=match):
        make()
