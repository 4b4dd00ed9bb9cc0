"""CFOV and Cramér–Rao bound (torchperiscope.analysis): algebra, hand-computed geometry, D11 maps."""

import math

import numpy as np
import pytest
import torch

from torchperiscope._checks import PeriscopeError
from torchperiscope.analysis import (
    PoseCRB,
    cfov_mask,
    cfov_polygon,
    crb,
    crb_map,
    fit_chi2,
    gain_test,
    noise_sigma,
    plot_cfov,
    pose_crb,
    rebinned_sigma,
    scene_extent,
)
from torchperiscope.geometry import Geometry, ScenePlane, Wall, area_resample, grid_quadrature
from torchperiscope.occluders import card, card_with_bar, chair
from torchperiscope.operators import polynomial_basis
from torchperiscope.transport import Transport
from torchperiscope.visibility import visibility

D11_POSE = torch.tensor([[0.475, 0.570, 0.214]], dtype=torch.float64)
D11_WALL = Wall(depth=1.03, x=(0.521, 0.9582), z=(0.048, 0.4852), resolution=(63, 63))


def d11_extended(h, w, wall=D11_WALL):
    """The D11 wall, card and pose, with the hidden plane widened beyond the monitor.

    The monitor rectangle x in [0.021, 0.429], z in [0.136, 0.4445] lies entirely inside the CFOV of
    the card at its measured pose (the CFOV is x in [-0.124, 0.586], z < 0.588), so it has no
    "outside" to compare with; the paper's Figs. 3-4 need a hidden region that crosses the boundary.
    """
    return Geometry(ScenePlane(x=(-0.4, 1.0), z=(0.0, 1.0), resolution=(h, w)), wall)


# ------------------------------------------------------------------------------------------ CRB


def random_tall(gen, M=37, N=11, B=None):
    shape = (M, N) if B is None else (B, M, N)
    return torch.randn(*shape, generator=gen, dtype=torch.float64) + 0.1


def test_crb_matches_normal_equations_inverse(gen):
    A = random_tall(gen)
    res = crb(A, sigma=0.7)
    ref = 0.49 * np.diag(np.linalg.inv(A.numpy().T @ A.numpy()))
    np.testing.assert_allclose(res.variance.numpy(), ref, rtol=1e-10)
    assert res.variance.shape == (11,) and res.variance.dtype == torch.float64
    assert not bool(res.ill_posed) and int(res.rank) == 11 and bool(res.estimable.all())
    s = np.linalg.svd(A.numpy(), compute_uv=False)
    assert float(res.condition) == pytest.approx(s[0] / s[-1], rel=1e-10)


def test_crb_row_permutation_and_scaling(gen):
    A = random_tall(gen, 41, 13)
    base = crb(A).variance
    perm = torch.randperm(41, generator=gen)
    torch.testing.assert_close(crb(A[perm]).variance, base, rtol=1e-11, atol=0)
    torch.testing.assert_close(crb(3.5 * A).variance, base / 3.5**2, rtol=1e-11, atol=0)
    torch.testing.assert_close(crb(A, sigma=2.0).variance, 4 * base, rtol=1e-12, atol=0)


def test_crb_batched_equals_per_matrix_and_float32(gen):
    A = random_tall(gen, 29, 7, B=3)
    res = crb(A)
    assert res.variance.shape == (3, 7) and res.rank.shape == (3,)
    for b in range(3):
        torch.testing.assert_close(res.variance[b], crb(A[b]).variance, rtol=1e-12, atol=0)
    r32 = crb(A.float())
    assert r32.variance.dtype == torch.float64
    assert r32.rtol == pytest.approx(29 * torch.finfo(torch.float32).eps)
    torch.testing.assert_close(r32.variance, crb(A.float().double()).variance, rtol=1e-9, atol=0)


def test_crb_rank_deficient_marks_unidentifiable_pixels(gen):
    A = random_tall(gen, 31, 6)
    A = torch.cat([A, A[:, :1]], 1)  # column 6 duplicates column 0: f_0 + f_6 is all one can see
    res = crb(A)
    assert bool(res.ill_posed) and int(res.rank) == 6 and float(res.condition) >= 1 / res.rtol
    est = res.estimable.tolist()
    assert est == [False, True, True, True, True, True, False]
    assert torch.isinf(res.variance[[0, 6]]).all()
    # the identifiable pixels: e_n in the row space, bound = [(A^T A)^+]_nn
    ref = np.diag(np.linalg.pinv(A.numpy().T @ A.numpy()))
    np.testing.assert_allclose(res.variance[1:6].numpy(), ref[1:6], rtol=1e-8)
    assert bool((res.variance_floor[[0, 6]] > 1e20).all()) and bool(torch.isfinite(res.variance_floor).all())
    # a zero column and a wide matrix (M < N: A^T A singular, generic null space touches every pixel)
    Z = random_tall(gen, 19, 5)
    Z[:, 2] = 0
    assert crb(Z).estimable.tolist() == [True, True, False, True, True]
    wide = crb(random_tall(gen, 5, 9))
    assert not bool(wide.estimable.any()) and math.isinf(float(wide.condition))
    zero = crb(torch.zeros(4, 3, dtype=torch.float64))
    assert int(zero.rank) == 0 and torch.isinf(zero.variance).all()


def test_crb_never_negative_on_nearly_singular(gen):
    # columns of a smooth kernel: A^T A is numerically singular; inv() would give negative diagonals
    x = torch.linspace(0, 1, 53, dtype=torch.float64)
    c = torch.linspace(0, 1, 17, dtype=torch.float64)
    A = 1 / (1 + (x[:, None] - c[None]) ** 2)
    res = crb(A)
    assert bool(res.ill_posed)
    assert bool((res.variance >= 0).all()) and bool((res.variance_floor >= 0).all())
    assert bool(torch.isinf(res.variance).any())


def test_crb_image_reshape(gen):
    res = crb(random_tall(gen, 40, 15, B=2))
    img = res.image((3, 5))
    assert img.shape == (2, 3, 5)
    torch.testing.assert_close(img[1, 2, 4], res.variance[1, 14])
    with pytest.raises(PeriscopeError, match="resolution"):
        res.image((4, 4))
    with pytest.raises(PeriscopeError, match="field"):
        res.image((3, 5), "rank")
    assert "CRBResult" in repr(res)


@pytest.mark.parametrize(
    "bad, match",
    [
        (torch.tensor([[1.0, float("nan")], [0.0, 1.0]]), "A: expected finite"),
        (torch.tensor([[1.0, float("inf")], [0.0, 1.0]]), "A: expected finite"),
        (torch.ones(5), r"A: expected shape \(B, M, N\)"),
        (torch.ones(2, 3, 4, 5), r"A: expected shape \(B, M, N\)"),
        (torch.ones(1, 0, 3), "no empty dimension"),
        (np.ones((3, 2)), "A: expected"),
        (torch.ones(1, 3, 2, dtype=torch.bfloat16), "float32 or float64"),
    ],
)
def test_crb_bad_input(bad, match):
    with pytest.raises(PeriscopeError, match=match):
        crb(bad)
    with pytest.raises(PeriscopeError, match="sigma: expected a noise level whose square is a normal float"):
        crb(torch.ones(3, 2, dtype=torch.float64), 1e200)  # before: an OverflowError at sigma ** 2


def test_crb_bad_parameters(gen):
    A = random_tall(gen)
    for kw, match in [
        ({"sigma": 0.0}, "sigma"),
        ({"sigma": float("nan")}, "sigma"),
        ({"rtol": -1.0}, "rtol"),
        ({"rtol": 2.0}, "rtol"),
        ({"null_tol": -1.0}, "null_tol"),
    ]:
        with pytest.raises(PeriscopeError, match=match):
            crb(A, **kw)


# ----------------------------------------------------------------------------------------- CFOV

# Hand geometry: D = 1, FOV = unit square, card of side 0.1 at y = 0.5 (magnification 2) with lower
# left corner (0.45, 0.45): from a source at x = s the shadow is [0.9 - s, 1.1 - s] in x (same in z),
# which meets [0, 1] iff -0.1 < s < 1.1.
HAND_WALL = Wall(1.0, (0.0, 1.0), (0.0, 1.0), (21, 23))
HAND_POSE = torch.tensor([[0.45, 0.5, 0.45]], dtype=torch.float64)


def test_cfov_mask_by_hand():
    # columns (largest x first): [1.3, 1.7] out, [0.9, 1.3] half in, [0.5, 0.9] in, [0.1, 0.5] in,
    # [-0.3, 0.1] half in; rows: [1.1, 1.5] out, [0.7, 1.1] in, [0.3, 0.7] in.
    g = Geometry(ScenePlane((-0.3, 1.7), (0.3, 1.5), (3, 5)), HAND_WALL)
    m = cfov_mask(g, card(0.1), HAND_POSE, samples=4)
    expect = torch.tensor([[0, 0, 0, 0, 0], [0, 0.5, 1, 1, 0.5], [0, 0.5, 1, 1, 0.5]], dtype=torch.float64)
    torch.testing.assert_close(m[0], expect, rtol=0, atol=0)
    poly = cfov_polygon(g, card(0.1), HAND_POSE)[0]
    np.testing.assert_allclose(
        np.sort(poly, 0), [[-0.1, -0.1], [-0.1, -0.1], [1.1, 1.1], [1.1, 1.1]], atol=1e-12
    )
    clipped = cfov_polygon(g, card(0.1), HAND_POSE, clip=True)[0]
    np.testing.assert_allclose(clipped.min(0), [-0.1, 0.3], atol=1e-12)
    np.testing.assert_allclose(clipped.max(0), [1.1, 1.1], atol=1e-12)


def test_cfov_mask_excludes_full_cover():
    # card of side 0.1 at y = 0.05 (magnification 20), lower-left (0.45, 0.05, 0.45): shadow x in
    # [9 - 19 s, 11 - 19 s]; it covers [0, 1] for 9/19 <= s <= 10/19 and misses it beyond
    # (8/19, 11/19). With z = 0.5 (covered in z) the source is in the CFOV iff x-partial.
    g = Geometry(ScenePlane((0.41, 0.65), (0.47, 0.53), (1, 4)), HAND_WALL)  # centres 0.62, 0.56, 0.50, 0.44
    pose = torch.tensor([[0.45, 0.05, 0.45]], dtype=torch.float64)
    m = cfov_mask(g, card(0.1), pose, samples=1)
    assert m[0, 0].tolist() == [0.0, 1.0, 0.0, 1.0]


def brute_force_mask(g, occ, pose, samples):
    V = occ.vertices(pose)
    src = grid_quadrature(g.scene, samples).points.reshape(-1, 3)
    xs, zs = g.wall.grid()
    lit = visibility(V, src, xs, zs, g.depth, g.wall.pixel_size, mode="hard")
    n = (lit < 0.5).sum((-1, -2))
    part = (n > 0) & (n < lit.shape[-1] * lit.shape[-2])
    return part.reshape(V.shape[0], g.N, -1).double().mean(-1).reshape(-1, *g.scene.resolution)


@pytest.mark.parametrize(
    "occ, pose",
    [
        (card_with_bar(0.075), [[0.475, 0.57, 0.214], [0.30, 0.20, 0.10]]),
        (card_with_bar(0.075), [[0.475, 0.57, 0.214, 0.3, -0.5, 0.2]]),
        (chair(), [[0.52, 0.60, 0.23]]),
        (card(0.3), [[0.3, 0.1, 0.1]]),  # large and close to the scene: a full-cover hole
    ],
)
def test_cfov_mask_equals_dense_visibility(occ, pose):
    g = d11_extended(9, 7, Wall(1.03, (0.521, 0.9582), (0.048, 0.4852), (17, 19)))
    pose = torch.tensor(pose, dtype=torch.float64)
    m = cfov_mask(g, occ, pose, samples=3)
    torch.testing.assert_close(m, brute_force_mask(g, occ, pose, 3), rtol=0, atol=0)


def test_cfov_polygon_d11_card_analytic():
    # card's CFOV is (1 - t) FOV + t card with t = D / (D - y): x in [(0.475 t - 0.9582) ... ]
    g = d11_extended(11, 13)
    poly = cfov_polygon(g, card(0.075), D11_POSE)[0]
    t = 1.03 / (1.03 - 0.570)
    x_lo, x_hi = 0.9582 + (0.475 - 0.9582) * t, 0.521 + (0.550 - 0.521) * t
    z_lo, z_hi = 0.4852 + (0.214 - 0.4852) * t, 0.048 + (0.289 - 0.048) * t
    np.testing.assert_allclose(poly.min(0), [x_lo, z_lo], atol=1e-12)
    np.testing.assert_allclose(poly.max(0), [x_hi, z_hi], atol=1e-12)
    assert (
        len(poly) == 4
        and x_hi == pytest.approx(0.58593, abs=1e-5)
        and z_hi == pytest.approx(0.58763, abs=1e-5)
    )


def test_cfov_polygon_agrees_with_mask_for_tilted_card():
    # a tilted card (varying y): the hull claim still holds; compare at patch centres away from the edge
    g = d11_extended(21, 23)
    pose = torch.tensor([[0.45, 0.55, 0.2, 0.4, 0.3, 0.1]], dtype=torch.float64)
    m = cfov_mask(g, card(0.075), pose, samples=1)[0].numpy() > 0.5
    poly = cfov_polygon(g, card(0.075), pose)[0]
    xs, zs = g.scene.centres()
    X, Z = np.meshgrid(xs.numpy(), zs.numpy())
    # signed distance to the convex polygon's edges (CCW: inside has all cross products > 0)
    e = np.roll(poly, -1, 0) - poly
    cr = e[:, 0, None, None] * (Z[None] - poly[:, 1, None, None]) - e[:, 1, None, None] * (
        X[None] - poly[:, 0, None, None]
    )
    dist = (cr / np.linalg.norm(e, axis=1)[:, None, None]).min(0)
    far = np.abs(dist) > 0.02  # 2 cm: wall-grid discretization blurs the boundary
    assert far.sum() > 300
    np.testing.assert_array_equal(m[far], dist[far] > 0)


def test_cfov_bad_input():
    g = d11_extended(5, 5)
    with pytest.raises(PeriscopeError, match="samples"):
        cfov_mask(g, card(), D11_POSE, samples=0)
    with pytest.raises(PeriscopeError, match="pose"):
        cfov_mask(g, card(), torch.ones(1, 4))
    with pytest.raises(PeriscopeError, match="between the scene plane"):
        cfov_polygon(g, card(), torch.tensor([[0.4, 1.2, 0.2]]))
    with pytest.raises(PeriscopeError, match="occluder"):
        cfov_mask(g, "card", D11_POSE)


def test_plot_cfov_draws_in_scene_metres():
    matplotlib = pytest.importorskip("matplotlib")
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    g = d11_extended(5, 7)
    fig, ax = plt.subplots()
    ax.imshow(np.zeros((5, 7)), extent=scene_extent(g))
    lines = plot_cfov(ax, g, cfov_polygon(g, card_with_bar(), D11_POSE)[0])
    assert len(lines) == 1 and lines[0].get_linestyle() == "--"
    assert ax.get_xlim() == (1.0, -0.4) and ax.get_ylim() == (0.0, 1.0)
    with pytest.raises(PeriscopeError, match="polygon"):
        plot_cfov(ax, g, np.zeros((3, 3)))
    plt.close(fig)


# ---------------------------------------------------------------------------------- D11 CRB maps


@pytest.fixture(scope="module")
def d11_map():
    return crb_map(d11_extended(10, 10), card_with_bar(0.075), D11_POSE, quadrature=4)


def test_d11_crb_inside_cfov_far_below_outside(d11_map):
    s = d11_map.summary()[0]
    assert s["n_in"] >= 20 and s["n_out"] >= 20
    assert s["occluded_estimable_in"] == 1.0 and s["occluded_estimable_out"] == 0.0
    assert s["occluded_median_out"] / s["occluded_median_in"] >= 1e6


def test_d11_no_occluder_no_advantage(d11_map):
    s = d11_map.summary()[0]
    ratio = s["unoccluded_median_out"] / s["unoccluded_median_in"]
    assert 1e-2 <= ratio <= 1e2
    # huge everywhere: not estimable in float64 anywhere, at least 1e6 x the occluded CFOV bound
    assert not bool(d11_map.result_free.estimable.any()) and bool(d11_map.result_free.ill_posed.all())
    assert float(d11_map.result_free.variance_floor.min()) >= 1e6 * s["occluded_median_in"]
    assert torch.isinf(d11_map.unoccluded).all()


def test_d11_cfov_boundary_matches_crb_transition(d11_map):
    crb_img = d11_map.result.image((10, 10), "variance_floor")[0]
    inside = d11_map.cfov[0] > 0.5
    threshold = math.sqrt(float(crb_img[inside].median()) * float(crb_img[~inside].median()))
    low = crb_img < threshold
    assert float((low == inside).double().mean()) >= 0.9
    # and the polygon, evaluated at patch centres, agrees with the mask
    poly = d11_map.polygon[0]
    xs, zs = d11_extended(10, 10).scene.centres()
    X, Z = np.meshgrid(xs.numpy(), zs.numpy())
    e = np.roll(poly, -1, 0) - poly
    cr = e[:, 0, None, None] * (Z[None] - poly[:, 1, None, None]) - e[:, 1, None, None] * (
        X[None] - poly[:, 0, None, None]
    )
    in_poly = (cr > 0).all(0)
    assert float((torch.from_numpy(in_poly) == inside).double().mean()) >= 0.9


def test_d11_monitor_plane_is_all_inside_cfov():
    g = Geometry(ScenePlane(x=(0.021, 0.429), z=(0.136, 0.4445), resolution=(7, 9)), D11_WALL)
    assert bool((cfov_mask(g, card_with_bar(0.075), D11_POSE, samples=2) == 1).all())


def test_cfov_polygon_per_part_and_batch():
    g = d11_extended(5, 5)
    pose = torch.tensor([[0.475, 0.570, 0.214], [0.40, 0.50, 0.15]], dtype=torch.float64)
    hulls = cfov_polygon(g, card_with_bar(0.075), pose)
    parts = cfov_polygon(g, card_with_bar(0.075), pose, per_part=True)
    assert len(hulls) == 2 and len(parts) == 2 and all(len(p) == 2 for p in parts)
    for hull, pp in zip(hulls, parts, strict=True):
        # the hull of all parts contains every part's polygon, and its vertices are parts' vertices
        allpts = np.concatenate(pp)
        assert all(any(np.allclose(v, w) for w in allpts) for v in hull)
    # clipped to the scene rectangle z >= 0 the hull equals the card's own region here
    clipped = cfov_polygon(g, card_with_bar(0.075), pose[:1], clip=True)[0]
    card_only = cfov_polygon(g, card(0.075), pose[:1], clip=True)[0]
    np.testing.assert_allclose(np.sort(clipped, 0), np.sort(card_only, 0), atol=1e-12)


# ------------------------------------------------------------------------------------- pose CRB

POSE_G = Geometry(
    ScenePlane((0.021, 0.429), (0.136, 0.4445), (6, 7)),
    Wall(1.03, (0.521, 0.9582), (0.048, 0.4852), (18, 17)),
)
POSE = torch.tensor([[0.52, 0.57, 0.30]], dtype=torch.float64)


def _pose_problem(gen):
    f = torch.rand(1, 2, 6, 7, generator=gen, dtype=torch.float64) + 0.2
    T = Transport(POSE_G, card(0.05), quadrature=2, visibility="soft", width=0.5, dtype=torch.float64)
    return f, T


def _fd(fn, h=1e-6):
    """Central differences of fn: (1, 3) pose -> (C M,) along x, y, z: (C M, 3)."""
    cols = []
    for i in range(3):
        e = torch.zeros(1, 3, dtype=torch.float64)
        e[0, i] = h
        cols.append((fn(POSE + e) - fn(POSE - e)) / (2 * h))
    return torch.stack(cols, 1)


def test_pose_crb_without_nuisances_is_the_gauss_newton_information(gen):
    f, T = _pose_problem(gen)
    res = pose_crb(POSE_G, card(0.05), POSE, f, 0.01, gain=False, shift=False, background=None, width=0.5)
    J = _fd(lambda p: T(f, p).reshape(-1))
    torch.testing.assert_close(res.fisher[0], J.T @ J / 0.01**2, rtol=1e-6, atol=0)
    torch.testing.assert_close(
        res.covariance[0] @ res.fisher[0], torch.eye(3, dtype=torch.float64), rtol=0, atol=1e-9
    )
    assert res.nuisances == 0
    twice = pose_crb(POSE_G, card(0.05), POSE, f, 0.02, gain=False, shift=False, background=None, width=0.5)
    torch.testing.assert_close(twice.std, 2 * res.std, rtol=1e-12, atol=0)


@pytest.mark.parametrize("free_scene", [False, True])
def test_pose_crb_nuisances_match_the_inverse_of_the_full_fisher(gen, free_scene):
    """Profiling out the nuisances (gains or the free scene, shift, background) by projection = the
    pose block of the inverse of the joint Fisher information, built here from finite differences."""
    f, T = _pose_problem(gen)
    gain = not free_scene  # the gains lie in a free scene's span
    res = pose_crb(
        POSE_G, card(0.05), POSE, f, 0.01, background=2, gain=gain, free_scene=free_scene, width=0.5
    )
    C, M = 2, 18 * 17
    Jp = _fd(lambda p: T(f, p).reshape(-1))
    h = 1e-6
    shifts = []
    for dx, dz in ((h, 0.0), (0.0, h)):
        s = POSE_G.scene
        moved = [
            Geometry(
                ScenePlane(
                    (s.x[0] + k * dx, s.x[1] + k * dx), (s.z[0] + k * dz, s.z[1] + k * dz), s.resolution
                ),
                POSE_G.wall,
            )
            for k in (1, -1)
        ]
        r = [
            Transport(g, card(0.05), quadrature=2, visibility="soft", width=0.5, dtype=torch.float64)(f, POSE)
            for g in moved
        ]
        shifts.append(((r[0] - r[1]) / (2 * h)).reshape(-1))
    y = T(f, POSE).reshape(C, M)
    basis = polynomial_basis(18, 17, 2).reshape(-1, M).T  # (M, 6)
    gains = torch.zeros(C * M, C, dtype=torch.float64)
    bg = torch.zeros(C * M, C * basis.shape[1], dtype=torch.float64)
    for c in range(C):
        gains[c * M : (c + 1) * M, c] = y[c]
        bg[c * M : (c + 1) * M, c * basis.shape[1] : (c + 1) * basis.shape[1]] = basis
    A = T.matrix(POSE)[0]
    patches = torch.block_diag(*[A] * C) if free_scene else torch.zeros(C * M, 0, dtype=torch.float64)
    J = torch.cat([Jp, torch.stack(shifts, 1), gains if gain else gains[:, :0], bg, patches], 1)
    full = torch.linalg.inv(J.T @ J / 0.01**2)
    torch.testing.assert_close(res.covariance[0], full[:3, :3], rtol=1e-5, atol=0)
    assert res.nuisances == J.shape[1] - 3
    known = pose_crb(
        POSE_G, card(0.05), POSE, f, 0.01, background=2, gain=gain, free_scene=free_scene, shift=False
    )
    assert bool((res.std > known.std).all())


def test_pose_crb_nuisance_images_are_free_per_channel(gen):
    """Wall images given as ``nuisance`` cost what the same polynomial as ``background`` costs."""
    f, _ = _pose_problem(gen)
    poly = polynomial_basis(18, 17, 2)[None].expand(2, -1, -1, -1)  # (C, 6, H, W)
    by_degree = pose_crb(POSE_G, card(0.05), POSE, f, 0.01, background=2)
    by_image = pose_crb(POSE_G, card(0.05), POSE, f, 0.01, background=None, nuisance=poly)
    torch.testing.assert_close(by_image.covariance, by_degree.covariance, rtol=1e-8, atol=0)
    with pytest.raises(PeriscopeError, match="nuisance: expected shape"):
        pose_crb(POSE_G, card(0.05), POSE, f, 0.01, nuisance=poly[:1])


def test_pose_crb_within_is_the_rayleigh_probability():
    s = 0.002
    cov = torch.diag(torch.tensor([s**2, 1e-12, s**2], dtype=torch.float64))[None]
    res = PoseCRB(cov, torch.linalg.inv(cov), cov.diagonal(dim1=-2, dim2=-1).sqrt(), 0, 1.0)
    for r in (s, 2 * s):
        assert abs(float(res.within(r)[0]) - (1 - math.exp(-(r**2) / (2 * s**2)))) < 0.005
    with pytest.raises(PeriscopeError, match="samples"):
        res.within(s, samples=0)


@pytest.mark.parametrize(
    "kw, match",
    [
        (dict(scene=torch.ones(1, 3, 5, 7, dtype=torch.float64)), "scene: expected shape"),
        (dict(sigma=0.0), "sigma"),
        (dict(background=-1), "background"),
        (dict(pose=torch.tensor([[5.0, 0.57, 0.30]], dtype=torch.float64)), "no information"),
        (dict(background=40), "nuisance terms and 3 pose parameters leave no information"),
        (dict(sigma=1e-300), "sigma: expected a noise level whose square is a normal float"),
    ],
)
def test_pose_crb_bad_input(kw, match):
    args = dict(pose=POSE, scene=torch.ones(1, 3, 6, 7, dtype=torch.float64), sigma=0.01) | kw
    with pytest.raises(PeriscopeError, match=match):
        pose_crb(POSE_G, card(0.05), **args)


def test_noise_sigma_on_a_penumbra_photo_and_its_binning(gen):
    H, W = 67, 61
    zz, xx = torch.meshgrid(
        torch.linspace(0, 1, H, dtype=torch.float64),
        torch.linspace(0, 1, W, dtype=torch.float64),
        indexing="ij",
    )
    shadow = torch.sigmoid((xx - 0.4) / 0.03) * torch.sigmoid((zz - 0.5) / 0.03)  # penumbrae ~2 px wide
    clean = (
        torch.stack([(1 + xx + zz**2) * (1 - 0.5 * shadow)] * 3)[None]
        * torch.tensor([1.0, 2.0, 0.5])[:, None, None]
    )
    truth = torch.tensor([0.01, 0.02, 0.005], dtype=torch.float64)
    y = clean + truth[:, None, None] * torch.randn(1, 3, H, W, generator=gen, dtype=torch.float64)
    # MAD of ~4000 residuals: ~2 % sampling sd, and the penumbrae bias it up a little
    assert torch.allclose(noise_sigma(y)[0], truth, rtol=0.08)
    # masked pixels (e.g. saturated) are left out: a block of junk changes nothing once masked
    junk = y.clone()
    junk[..., 10:30, 5:25] = 50 * torch.rand(3, 20, 20, generator=gen, dtype=torch.float64)
    valid = torch.ones(1, 1, H, W, dtype=torch.bool)
    valid[..., 10:30, 5:25] = False
    assert torch.allclose(noise_sigma(junk, valid)[0], truth, rtol=0.08)
    assert bool((noise_sigma(junk)[0] > 1.1 * truth).all())
    # 2 x 2 binning halves white noise: the estimate on the binned photo matches rebinned_sigma
    noise = truth[:, None, None] * torch.randn(1, 3, 2 * H, 2 * W, generator=gen, dtype=torch.float64)
    binned = torch.nn.functional.avg_pool2d(noise, 2)
    expected = rebinned_sigma(noise_sigma(noise), (2 * H, 2 * W), (H, W))
    assert torch.allclose(noise_sigma(binned), expected, rtol=0.05)
    assert rebinned_sigma(1.0, (126, 126), (63, 63)) == 0.5
    # a fractional ratio (200 images of unit white noise): the level of smooth components (the sd of
    # the image mean, times sqrt(h w)) is sqrt(h w / (H W)); the per-pixel sd is below it (126 -> 32:
    # 0.233 against 0.254, 120 x 100 -> 100 x 63: 0.55 against 0.72)
    for source, target in (((126, 126), (32, 32)), ((120, 100), (100, 63))):
        binned = area_resample(torch.randn(400, *source, generator=gen, dtype=torch.float64), target)
        smooth = float(binned.mean((-2, -1)).std()) * math.sqrt(math.prod(target))
        assert rebinned_sigma(1.0, source, target) == pytest.approx(smooth, rel=0.1), (source, target)
        assert float(binned.square().mean().sqrt()) < 0.95 * rebinned_sigma(1.0, source, target)
    with pytest.raises(PeriscopeError, match=r"target: expected no finer a grid than the source \(10, 10\)"):
        rebinned_sigma(1.0, (10, 10), (20, 20))
    with pytest.raises(PeriscopeError, match="source: expected an integer >= 1, got 0"):
        rebinned_sigma(1.0, (0, 10), (5, 5))


def test_noise_sigma_refuses_bad_input():
    with pytest.raises(PeriscopeError, match=r"photo: expected at least 3 x 3 pixels, got 2 x 9"):
        noise_sigma(torch.ones(1, 3, 2, 9))
    with pytest.raises(PeriscopeError, match="photo: expected finite values"):
        noise_sigma(torch.full((1, 3, 9, 9), float("nan")))
    with pytest.raises(PeriscopeError, match=r"valid: expected batch 1 or 2"):
        noise_sigma(torch.ones(2, 3, 9, 9), torch.ones(3, 1, 9, 9, dtype=torch.bool))
    with pytest.raises(PeriscopeError, match="fewer than 25 valid"):
        noise_sigma(torch.ones(1, 3, 9, 9), torch.zeros(1, 1, 9, 9, dtype=torch.bool))


def test_fit_chi2_is_one_for_the_model_and_large_for_what_it_misses(gen):
    """A photo the model can produce (its scene, a quadratic background) plus white noise: reduced
    chi-square ~1 per channel; an unmodelled sharp patch of light: far above 1; a pose whose
    shadow leaves the wall (rank-deficient model) stays exact against numpy's SVD solver."""
    g = Geometry(
        ScenePlane((0.021, 0.429), (0.136, 0.4445), (7, 9)),
        Wall(1.03, (0.521, 0.9582), (0.048, 0.4852), (41, 37)),
    )
    occ, p = card(0.05), torch.tensor([[0.6, 0.57, 0.25]], dtype=torch.float64)
    A = Transport(g, occ, quadrature=2, visibility="soft", width=0.5, dtype=torch.float64)
    f = torch.rand(1, 3, 7, 9, generator=gen, dtype=torch.float64)
    clean = A(f, p) + 0.3 * polynomial_basis(41, 37, 2, True, torch.float64)[[0, 1, 5]].sum(0)
    sigma = 1e-3 * float(clean.abs().mean())
    y = clean + sigma * torch.randn(clean.shape, generator=gen, dtype=torch.float64)
    chi = fit_chi2(y, g, occ, p, sigma, background=2)
    assert torch.allclose(chi, torch.ones(3, dtype=torch.float64), atol=0.08)  # m - p ~ 1450: sd ~0.04
    lit = y.clone()
    lit[..., 5:9, 20:25] += 20 * sigma  # a patch of light the model has no column for
    assert bool((fit_chi2(lit, g, occ, p, sigma, background=2) > 3).all())
    far = torch.tensor([[0.40, 0.90, 0.05]], dtype=torch.float64)  # the shadow mostly off the wall
    X = torch.cat(
        [A.matrix(far)[0], polynomial_basis(41, 37, 2, True, torch.float64).flatten(-2).T], 1
    ).numpy()
    X, Y = X / np.linalg.norm(X, axis=0), y[0].flatten(-2).T.numpy()
    s = np.linalg.svd(X, compute_uv=False)
    rank = int(np.sum(s > 1e-10 * s[0]))
    assert rank < X.shape[1] and s[-1] < 1e-14 * s[0]  # numerically rank-deficient
    rss = ((Y - X @ np.linalg.lstsq(X, Y, rcond=1e-10)[0]) ** 2).sum(0)
    got = fit_chi2(y, g, occ, far, sigma, background=2).numpy()
    assert np.allclose(got, rss / (sigma**2 * (X.shape[0] - rank)), rtol=1e-6)
    # a noise level per channel: each channel's chi-square against its own
    own = torch.tensor([0.5, 1.0, 2.0], dtype=torch.float64) * sigma
    torch.testing.assert_close(fit_chi2(y, g, occ, p, own, background=2), chi / own.square() * sigma**2)
    both = gain_test(y, g, occ, p, own, background=2)
    torch.testing.assert_close(
        both.delta, gain_test(y, g, occ, p, sigma, background=2).delta * sigma**2 / own**2
    )
    with pytest.raises(
        PeriscopeError, match=r"sigma: expected one noise level or 3 \(one per channel\), got 2"
    ):
        fit_chi2(y, g, occ, p, [sigma, sigma])
    with pytest.raises(PeriscopeError, match=r"photo: expected shape \(1, C, H, W\), got \(2, 3, 41, 37\)"):
        fit_chi2(torch.cat([y, y]), g, occ, p, sigma)
    with pytest.raises(PeriscopeError, match="valid: no valid pixel"):
        fit_chi2(y, g, occ, p, sigma, valid=torch.zeros(1, 1, 41, 37, dtype=torch.bool))
    with pytest.raises(PeriscopeError, match="nuisance: expected finite"):
        fit_chi2(y, g, occ, p, sigma, nuisance=torch.full((1, 1, 41, 37), float("nan")))
    with pytest.raises(PeriscopeError, match="degree: expected a polynomial degree >= 1"):
        gain_test(y, g, occ, p, sigma, degree=0)
    # before: two poses silently fitted with the first, background -1 as 0, a degree 2.5 a TypeError
    with pytest.raises(PeriscopeError, match=r"pose: expected one pose \(1, 3 \| 6\) for the one photo"):
        fit_chi2(y, g, occ, torch.cat([p, far]), sigma)
    for bad in (-1, 2.5):
        with pytest.raises(PeriscopeError, match="background: expected None or a polynomial degree >= 0"):
            fit_chi2(y, g, occ, p, sigma, background=bad)
    with pytest.raises(PeriscopeError, match="gain: expected a polynomial degree >= 1, got 0"):
        fit_chi2(y, g, occ, p, sigma, gain=0)


def test_fit_chi2_with_a_wall_gain_explains_vignetting(gen):
    """The model's photo times a smooth gain (8 % across the wall), plus noise: reduced chi-square
    far above 1 without a gain, ~1 with ``gain=2`` (its columns come from the channel's own fit, so
    the photo's noise is not fitted: ~1 on the plain photo too)."""
    g = Geometry(
        ScenePlane((0.021, 0.429), (0.136, 0.4445), (7, 9)),
        Wall(1.03, (0.521, 0.9582), (0.048, 0.4852), (41, 37)),
    )
    occ, p = card(0.05), torch.tensor([[0.6, 0.57, 0.25]], dtype=torch.float64)
    A = Transport(g, occ, quadrature=2, visibility="soft", width=0.5, dtype=torch.float64)
    clean = A(0.5 + torch.rand(1, 3, 7, 9, generator=gen, dtype=torch.float64), p)
    q = polynomial_basis(41, 37, 2, False, torch.float64)  # z, z^2, x, xz, x^2
    vignetted = clean * (1 - 0.04 * (q[1] + q[4]))
    sigma = 2e-4 * float(clean.abs().mean())
    noise = sigma * torch.randn(clean.shape, generator=gen, dtype=torch.float64)
    assert bool((fit_chi2(vignetted + noise, g, occ, p, sigma) > 3).all())
    for y in (vignetted + noise, clean + noise):
        chi = fit_chi2(y, g, occ, p, sigma, gain=2)
        assert torch.allclose(chi, torch.ones(3, dtype=torch.float64), atol=0.1)
    # the likelihood-ratio test: the gain's 15 terms explain the vignetting, not the noise
    plain, vign = gain_test(clean + noise, g, occ, p, sigma), gain_test(vignetted + noise, g, occ, p, sigma)
    assert plain.dof == 5 and plain.p_value > 1e-3 and float(plain.delta.sum()) < 60
    assert vign.p_value < 1e-12 and torch.allclose(vign.chi2, fit_chi2(vignetted + noise, g, occ, p, sigma))
    # its size: the applied gain varies by 8 % (measured 9.2-9.4 %: the scene took part of it before)
    assert bool((plain.range < 0.03).all()) and bool(((vign.range > 0.07) & (vign.range < 0.12)).all())
    # the same numbers as numpy's joint least squares on unit-norm columns (the model's condition is
    # ~3e10: the singular values kept are those above 1e-10 of the largest, as in the fit)
    X = torch.cat([A.matrix(p)[0], torch.ones(41 * 37, 1, dtype=torch.float64)], 1).numpy()
    X, Y = X / np.linalg.norm(X, axis=0), (vignetted + noise)[0].flatten(-2).T.numpy()
    qf = q.flatten(-2).T.numpy()
    for c in range(3):
        fit = X @ np.linalg.lstsq(X, Y[:, c], rcond=1e-10)[0]
        cols = qf * fit[:, None]
        norm = np.linalg.norm(cols, axis=0)
        coef = np.linalg.lstsq(np.concatenate([X, cols / norm], 1), Y[:, c], rcond=1e-10)[0]
        a = coef[X.shape[1] :] / norm
        rss = ((Y[:, c] - fit) ** 2).sum(), ((Y[:, c] - X @ coef[: X.shape[1]] - cols @ a) ** 2).sum()
        assert math.isclose(float(vign.delta[c]), (rss[0] - rss[1]) / sigma**2, rel_tol=1e-6)
        gain = qf @ a  # the truncated directions share out the coefficients a little differently
        assert math.isclose(float(vign.range[c]), gain.max() - gain.min(), rel_tol=1e-4)
        # the gain itself (coefficients in polynomial_basis order: what the pipeline divides out)
        fitted = qf @ vign.coefficients[c].numpy()
        assert np.abs(fitted - gain).max() < 1e-4 * (gain.max() - gain.min())
    # range_se: what the noise alone makes of the range. The 8 % gain is resolved, the plain
    # photo's range is not; over 20 noise draws the plain range's median is 0.76 of range_se with the
    # model alone and 0.70 with a degree-6 background, which spans most of the gain's columns: there
    # the plain range reads 12 % (up to 30 %), the ambient run's false alarm, and is never resolved
    assert vign.resolved_range() == float(vign.range.max()) and plain.resolved_range() == 0.0
    assert bool(vign.resolved().all()) and not bool(plain.resolved().any())
    for background, lo, hi in ((0, 0.0, 0.03), (6, 0.08, 0.2)):
        ys = [clean + sigma * torch.randn(clean.shape, generator=gen, dtype=torch.float64) for _ in range(20)]
        tests = [gain_test(y, g, occ, p, sigma, background=background) for y in ys]
        spans = torch.stack([t.range for t in tests])
        ratio = float(spans.median() / torch.stack([t.range_se for t in tests]).mean())
        assert lo < float(spans.median()) < hi and 0.5 < ratio < 1.0
        assert sum(t.resolved_range() > 0 for t in tests) <= 1
