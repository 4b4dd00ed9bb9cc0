"""TV prox, TV-FISTA, baselines and the unrolled solver: optimality and invariances, not snapshots."""

import math

import numpy as np
import pytest
import scipy.optimize
import torch

from torchperiscope._checks import PeriscopeError
from torchperiscope.operators import Dense, Differencing, MatrixFree, Weighted, edge_weights, grad2d
from torchperiscope.solvers import (
    NormalEquations,
    UnrolledTVFISTA,
    fit_scale,
    least_squares,
    prox_tv,
    select_lambda,
    tikhonov,
    tv_fista,
    tv_norm,
)

F64 = torch.float64
H, W, h, w = 13, 11, 7, 5


def _scene(B: int, C: int) -> torch.Tensor:
    f = torch.zeros(B, C, h, w, dtype=F64)
    f[..., 1:5, 1:4] = 1.0
    f[:, -1, 2:, :] += 0.7
    return f * torch.linspace(1.0, 0.5, B, dtype=F64).view(B, 1, 1, 1)


def _setup(gen, B=2, C=3, batched=False, noise=0.05):
    """A positive random transport, a piecewise-constant scene, a photo with background and noise."""
    A = torch.rand(*((B,) if batched else ()), H * W, h * w, generator=gen, dtype=F64)
    op = Dense(A, (H, W), (h, w))
    f0 = _scene(B, C)
    y = op.apply(f0) + 0.3 + noise * torch.randn(B, C, H, W, generator=gen, dtype=F64)
    return op, y, f0


def _explicit(op, weights=None):
    """K = W D A as explicit matrices (*batch, 2HW, N) and a function for its data, for references."""
    K = Differencing(H, W) @ op
    if weights is not None:
        K = Weighted(edge_weights(weights)) @ K
    return K


def _fixed_point_residual(K, y, f, lam_eff, weights=None):
    """||T(f) - f|| / ||f||, T the exact forward-backward step with step 1/L (optimality: 0)."""
    z = grad2d(y) if weights is None else edge_weights(weights) * grad2d(y)
    G = K.gram_matrix()
    L = float(torch.linalg.eigvalsh(G).max())
    grad = K.adjoint(K.apply(f) - z)
    Tf, _ = prox_tv(f - grad / L, lam_eff / L, 0.0, None, n_iter=20000)
    return float((Tf - f).norm() / f.norm())


# ---------------------------------------------------------------------------------------------- TV


def test_tv_norm_values():
    step = torch.tensor([[0.0, 1.0], [0.0, 1.0]], dtype=F64)  # a vertical edge of height 2, jump 1
    diag = torch.tensor([[0.0, 1.0], [1.0, 1.0]], dtype=F64)  # one pixel with dx = dz = 1
    assert float(tv_norm(step)) == 2.0
    assert abs(float(tv_norm(diag)) - math.sqrt(2)) < 1e-15
    assert tv_norm(torch.ones(2, 3, h, w)).shape == (2, 3) and float(tv_norm(torch.ones(h, w))) == 0.0


# ------------------------------------------------------------------------------------------ prox_tv


def _scipy_prox(v: np.ndarray, t: float, lo: float | None, up: float | None) -> np.ndarray:
    """Brute-force box-constrained TV prox: scipy SLSQP on its dual (|p_rc| <= 1), then the primal.

    ``u(p) = clip(v + t div p)``; the dual is maximized by a generic SQP method (not FGP), with
    the structurally zero dual entries (last column of p_x, last row of p_z) left out.
    """
    hh, ww = v.shape
    nx = hh * (ww - 1)

    def unpack(q):
        p = np.zeros((2, hh, ww))
        p[0, :, :-1] = q[:nx].reshape(hh, ww - 1)
        p[1, :-1] = q[nx:].reshape(hh - 1, ww)
        return p

    def primal(p):
        div = np.zeros((hh, ww))
        div[:, 1:] += p[0, :, :-1]
        div[:, :-1] -= p[0, :, :-1]
        div[1:] += p[1, :-1]
        div[:-1] -= p[1, :-1]
        return np.clip(v - t * div, lo, up)

    def neg_dual(q):
        p = unpack(q)
        u = primal(p)
        gx, gz = np.diff(u, axis=1), np.diff(u, axis=0)
        value = 0.5 * ((u - v) ** 2).sum() + t * ((gx * p[0, :, :-1]).sum() + (gz * p[1, :-1]).sum())
        return -value, -t * np.concatenate([gx.ravel(), gz.ravel()])

    def cons(q):
        return (1 - (unpack(q) ** 2).sum(0)).ravel()

    def cons_jac(q):
        p = unpack(q)
        jac = np.zeros((hh * ww, q.size))
        for r in range(hh):
            for c in range(ww):
                if c < ww - 1:
                    jac[r * ww + c, r * (ww - 1) + c] = -2 * p[0, r, c]
                if r < hh - 1:
                    jac[r * ww + c, nx + r * ww + c] = -2 * p[1, r, c]
        return jac

    res = scipy.optimize.minimize(
        neg_dual,
        np.zeros(nx + (hh - 1) * ww),
        jac=True,
        method="SLSQP",
        constraints=[{"type": "ineq", "fun": cons, "jac": cons_jac}],
        options={"ftol": 1e-16, "maxiter": 2000},
    )
    return primal(unpack(res.x))


@pytest.mark.parametrize("t, lo, up", [(0.4, 0.0, 0.8), (0.25, None, None), (1.5, 0.0, None)])
def test_prox_tv_matches_brute_force(gen, t, lo, up):
    v = (torch.randn(4, 3, generator=gen, dtype=F64) + 0.3).numpy()
    u, _ = prox_tv(torch.from_numpy(v)[None, None], t, lo, up, n_iter=5000)
    u = u[0, 0]
    np.testing.assert_allclose(u.numpy(), _scipy_prox(v, t, lo, up), atol=1e-6, rtol=0)

    # and, independently of any dual: no feasible perturbation lowers the primal objective
    def objective(x):
        return 0.5 * float((x - torch.from_numpy(v)).square().sum()) + t * float(tv_norm(x))

    best = objective(u)
    for _ in range(200):
        x = u + 1e-3 * torch.randn(4, 3, generator=gen, dtype=F64)
        x = x.clamp(lo, up) if lo is not None or up is not None else x
        assert objective(x) >= best - 1e-12


def test_prox_tv_zero_threshold_is_the_box_and_warm_start_is_a_fixed_point(gen):
    v = torch.randn(2, 3, h, w, generator=gen, dtype=F64)
    u, _ = prox_tv(v, 0.0, 0.0, 0.5, n_iter=3)
    torch.testing.assert_close(u, v.clamp(0.0, 0.5), rtol=0, atol=0)
    u, dual = prox_tv(v, 0.3, n_iter=4000)
    u1, _ = prox_tv(v, 0.3, n_iter=1, dual=dual)
    torch.testing.assert_close(u1, u, rtol=0, atol=1e-10)


def test_prox_tv_batch_with_per_item_thresholds_equals_loop(gen):
    v = torch.randn(2, 3, h, w, generator=gen, dtype=F64)
    t = torch.tensor([[0.1, 0.2, 0.0], [0.3, 0.05, 1.0]], dtype=F64)
    u, dual = prox_tv(v, t, n_iter=30)
    assert dual.shape == (2, 3, 2, h, w)
    for b in range(2):
        for c in range(3):
            ub, _ = prox_tv(v[b, c], float(t[b, c]), n_iter=30)
            torch.testing.assert_close(u[b, c], ub, rtol=0, atol=1e-14)
    # per-image early stop: each image stops on its own, so the batch still equals the loop
    tol = torch.tensor([[1e-3, 1e-6, 0.0], [1e-4, 1e-2, 1e-5]], dtype=F64)
    u, _ = prox_tv(v, t, n_iter=500, tol=tol)
    exact, _ = prox_tv(v, t, n_iter=5000)
    for b in range(2):
        for c in range(3):
            ub, _ = prox_tv(v[b, c], float(t[b, c]), n_iter=500, tol=float(tol[b, c]))
            torch.testing.assert_close(u[b, c], ub, rtol=0, atol=1e-14)
    err = (u - exact).flatten(2).norm(dim=-1) / exact.flatten(2).norm(dim=-1)
    assert float(err[0, 1]) < 1e-4 < float(err[1, 1])  # tighter tolerance, closer to the prox


# ----------------------------------------------------------------------------------------- tv_fista


def test_tv_fista_first_order_optimality(gen):
    op, y, _ = _setup(gen)
    f, hist = tv_fista(op, y, 0.01, max_iter=5000, tol=1e-11)
    assert hist.converged and hist.rel_change[-1] <= 1e-11
    assert int((f == 0).sum()) > 0 and float(f.max()) > 0  # the box and the TV both matter here
    K = _explicit(op)
    # lam_eff = lam ||D y|| ||D A 1|| / sqrt(h w), per photo and channel
    k1 = K.apply(torch.ones(1, 1, h, w, dtype=F64)).flatten(2).norm(dim=-1)
    expected = 0.01 * grad2d(y).flatten(2).norm(dim=-1) * k1 / math.sqrt(h * w)
    torch.testing.assert_close(hist.lam_eff, expected, rtol=1e-12, atol=0)
    assert _fixed_point_residual(K, y, f, hist.lam_eff) < 1e-8


@pytest.mark.parametrize("variant", ["monotone", "backtracking", "weighted_batched"])
def test_tv_fista_variants_reach_the_optimum(gen, variant):
    batched = variant == "weighted_batched"
    op, y, _ = _setup(gen, batched=batched)
    weights = None
    if batched:
        weights = (torch.rand(2, 3, H, W, generator=gen, dtype=F64) > 0.1).to(F64)
    kwargs = {
        "monotone": variant == "monotone",
        "step": "backtracking" if variant == "backtracking" else None,
    }
    f, hist = tv_fista(op, y, 0.01, weights=weights, max_iter=5000, tol=1e-11, **kwargs)
    assert hist.converged
    assert _fixed_point_residual(_explicit(op, weights), y, f, hist.lam_eff, weights) < 1e-8
    if variant == "backtracking":
        L = torch.linalg.eigvalsh(_explicit(op).gram_matrix()).max()
        steps = torch.stack(hist.step)
        assert bool((steps >= 1 / (2 * L)).all())  # L_k <= 2 L when doubling from below


def test_monotone_variant_never_increases_the_objective(gen):
    op, y, _ = _setup(gen, noise=0.2)
    L = float(torch.linalg.eigvalsh(_explicit(op).gram_matrix()).max())
    common = {"max_iter": 300, "tol": 0.0, "step": 1 / L, "inner_iter": 10, "inner_tol": 0.0}
    _, plain = tv_fista(op, y, 0.02, **common)
    f_m, mono = tv_fista(op, y, 0.02, monotone=True, **common)
    obj_plain, obj_mono = torch.stack(plain.objective), torch.stack(mono.objective)
    assert bool((obj_plain.diff(dim=0) > 0).any())  # plain FISTA does oscillate on this problem
    assert bool((obj_mono.diff(dim=0) <= 0).all())
    torch.testing.assert_close(obj_mono[-1], obj_plain[-1], rtol=1e-9, atol=0)


def _smooth_transport() -> Dense:
    """An ill-conditioned smooth kernel (cond(K^T K) ~ 1e3), where acceleration shows."""
    wall = torch.stack(torch.meshgrid(torch.linspace(0, 1, H), torch.linspace(0, 1, W), indexing="ij"), -1)
    scene = torch.stack(torch.meshgrid(torch.linspace(0, 1, h), torch.linspace(0, 1, w), indexing="ij"), -1)
    dist2 = (wall.reshape(-1, 1, 2) - scene.reshape(1, -1, 2)).square().sum(-1).to(F64)
    return Dense(1 / (1 + dist2 / 0.09), (H, W), (h, w))


def test_ista_goes_downhill_and_fista_is_faster(gen):
    op = _smooth_transport()
    y = op.apply(_scene(2, 3)) + 0.3 + 0.01 * torch.randn(2, 3, H, W, generator=gen, dtype=F64)
    best = tv_fista(op, y, 0.01, max_iter=20000, tol=1e-10, monotone=True)[1].objective[-1]
    # ISTA is monotone with an accurate prox (10 warm-started inner iterations leave ~1e-8 wiggles)
    _, ista = tv_fista(op, y, 0.01, max_iter=50, tol=0.0, accelerate=False, inner_iter=50)
    _, fista = tv_fista(op, y, 0.01, max_iter=50, tol=0.0)
    obj = torch.stack(ista.objective)
    assert bool((obj.diff(dim=0) <= 1e-12 * obj[:-1].abs()).all())
    assert bool((fista.objective[-1] - best < 0.05 * (ista.objective[-1] - best)).all())


def test_lambda_zero_reproduces_least_squares(gen):
    op, y, _ = _setup(gen)
    f_ls = least_squares(op, y)
    f, hist = tv_fista(op, y, 0.0, lower=None, max_iter=5000, tol=1e-14)
    assert hist.converged
    torch.testing.assert_close(f, f_ls, rtol=0, atol=1e-9 * float(f_ls.abs().max()))
    f_small, _ = tv_fista(op, y, 1e-9, lower=None, max_iter=5000, tol=1e-14)
    assert float((f_small - f_ls).norm() / f_ls.norm()) < 1e-6


def test_gram_path_equals_plain_path(gen):
    op, y, _ = _setup(gen, batched=True)
    weights = torch.rand(1, 3, H, W, generator=gen, dtype=F64)
    L = torch.linalg.eigvalsh(_explicit(op, weights).gram_matrix())[..., -1].max()
    common = {"weights": weights, "max_iter": 40, "tol": 0.0, "step": float(1 / L)}
    f_g, h_g = tv_fista(op, y, 0.01, gram=True, **common)
    f_p, h_p = tv_fista(op, y, 0.01, gram=False, **common)
    assert h_g.gram and not h_p.gram
    torch.testing.assert_close(f_g, f_p, rtol=0, atol=1e-10)
    torch.testing.assert_close(torch.stack(h_g.objective), torch.stack(h_p.objective), rtol=1e-10, atol=0)
    # default step: both paths' power iterations (on K^T K, on K) give 1 / (1.05 L) from just above
    exact = 1 / (1.05 * torch.linalg.eigvalsh(_explicit(op, weights).gram_matrix())[..., -1]).expand(2, 3)
    for use_gram in (True, False):
        s = tv_fista(op, y, 0.01, weights=weights, max_iter=1, gram=use_gram)[1].step[0]
        assert bool(((s >= exact * (1 - 1e-12)) & (s <= exact * 1.01)).all())  # L within 1 %
    assert tv_fista(op, y, 0.01, max_iter=40)[1].gram  # 'auto' picks it: N = 35 << M = 286


@pytest.mark.parametrize("batched", [False, True])
def test_batch_of_photos_equals_looping(gen, batched):
    op, y, _ = _setup(gen, B=3, C=2, batched=batched)
    f, _ = tv_fista(op, y, 0.01, max_iter=50, tol=0.0)
    for b in range(3):
        op_b = Dense(op.A[b], (H, W), (h, w)) if batched else op
        for c in range(2):
            f_bc, _ = tv_fista(op_b, y[b : b + 1, c : c + 1], 0.01, max_iter=50, tol=0.0)
            torch.testing.assert_close(f[b : b + 1, c : c + 1], f_bc, rtol=0, atol=1e-12)


def test_batch_items_stop_on_their_own(gen):
    """With a tolerance, an item that converges is held while the others go on: each result is
    the one it gets alone (before, the batch stopped together, 81 iterations for an item that stops
    at 59 alone: 4e-4 relative apart)."""
    op, y, _ = _setup(gen, B=3, C=1)
    y = y * torch.tensor([1.0, 3.0, 0.2], dtype=F64)[:, None, None, None] + torch.rand(
        3, 1, H, W, generator=gen, dtype=F64
    )
    f, hist = tv_fista(op, y, 0.01, max_iter=2000, tol=1e-6)
    alone = [tv_fista(op, y[b : b + 1], 0.01, max_iter=2000, tol=1e-6) for b in range(3)]
    assert hist.converged and len({a[1].n_iter for a in alone}) > 1  # they stop at different steps
    assert hist.n_iter == max(a[1].n_iter for a in alone)
    for b, (f_b, _) in enumerate(alone):
        torch.testing.assert_close(f[b : b + 1], f_b, rtol=0, atol=1e-12)


def test_lambda_normalization_is_exposure_and_scale_invariant(gen):
    op, y, _ = _setup(gen)
    common = {"max_iter": 300, "tol": 1e-9}
    f, hist = tv_fista(op, y, 0.01, **common)
    f_bright, hist_bright = tv_fista(op, 1000 * y, 0.01, **common)
    assert hist_bright.n_iter == hist.n_iter
    assert float((f_bright - 1000 * f).norm() / (1000 * f).norm()) < 1e-6
    # A -> 7 A gives f -> f / 7; W -> 3 W changes nothing
    f_a, _ = tv_fista(Dense(7 * op.A, (H, W), (h, w)), y, 0.01, **common)
    assert float((7 * f_a - f).norm() / f.norm()) < 1e-6
    f_w, _ = tv_fista(op, y, 0.01, weights=torch.full((1, 1, H, W), 3.0, dtype=F64), **common)
    assert float((f_w - f).norm() / f.norm()) < 1e-6


def test_excluded_pixels_do_not_influence_the_fit(gen):
    op, y, _ = _setup(gen, B=1, C=1)
    mask = torch.ones(1, 1, H, W, dtype=F64)
    mask[..., 3, 4] = 0
    mask[..., 8:10, 2] = 0
    y_bad = y.clone()
    y_bad[mask == 0] = 1e4  # saturated / hot pixels
    f, _ = tv_fista(op, y, 0.01, weights=mask, max_iter=200, tol=0.0)
    f_bad, _ = tv_fista(op, y_bad, 0.01, weights=mask, max_iter=200, tol=0.0)
    torch.testing.assert_close(f_bad, f, rtol=0, atol=1e-10)


def test_history_callback_and_dtype(gen):
    op, y, _ = _setup(gen)
    seen = []

    def callback(it, f, hist):
        seen.append((it, hist.n_iter))
        return it == 4

    f, hist = tv_fista(op, y, 0.01, max_iter=100, callback=callback)
    assert hist.n_iter == 5 and seen[-1] == (4, 5) and not hist.converged
    assert hist.objective[0].dtype == F64 and hist.objective[0].shape == (2, 3)
    assert len(hist.time) == len(hist.step) == len(hist.rel_change) == 5 and hist.setup_time > 0
    f32, h32 = tv_fista(op.to(torch.float32), y.float(), 0.01, max_iter=300)
    assert f32.dtype == torch.float32 and h32.objective[-1].dtype == F64
    f64, _ = tv_fista(op, y, 0.01, max_iter=300)
    assert float((f32.double() - f64).norm() / f64.norm()) < 1e-3


def test_matrix_free_operator_runs_the_plain_path(gen):
    op, y, _ = _setup(gen, B=1, C=2)
    mf = MatrixFree(op.apply, None, (h, w), (H, W))
    f_mf, hist = tv_fista(mf, y, 0.01, max_iter=8, tol=0.0, gram="auto")
    f_d, _ = tv_fista(op, y, 0.01, max_iter=8, tol=0.0, gram=False)
    assert not hist.gram
    # the cost model (solvers._use_gram), in multiply-adds: K = D A with cost(A) = 143 * 35 (the
    # dense default of a MatrixFree) + cost(D) = 286; build 35 * 5291, a plain iteration
    # 2 images * 2 * 5291 = 21164, a Gram iteration 2 * 4 * 35^2 = 9800: break-even after 16.3
    assert not tv_fista(mf, y, 0.01, max_iter=16, tol=0.0)[1].gram
    assert tv_fista(mf, y, 0.01, max_iter=17, tol=0.0)[1].gram
    assert not tv_fista(MatrixFree(op.apply, None, (h, w), (H, W), cost=100), y, 0.01, max_iter=17)[1].gram
    torch.testing.assert_close(f_mf, f_d, rtol=0, atol=1e-10)


# ---------------------------------------------------------------------------------------- baselines


def test_least_squares_recovers_the_scene_through_a_constant_background(gen):
    op, _, f0 = _setup(gen)
    y = op.apply(f0) + 12.5  # differencing cancels any constant background exactly
    torch.testing.assert_close(least_squares(op, y), f0, rtol=0, atol=1e-9)
    assert float((least_squares(op, y, differencing=False) - f0).abs().max()) > 1e-3


def test_tikhonov_solves_its_normal_equations(gen):
    op, y, _ = _setup(gen)
    weights = torch.rand(2, 1, H, W, generator=gen, dtype=F64)
    lam = 0.3
    f = tikhonov(op, y, lam, weights=weights)
    K = _explicit(op, weights)
    G = K.gram_matrix()  # (2, 1, N, N)
    mu = lam * G.diagonal(dim1=-2, dim2=-1).sum(-1) / (h * w)
    z = edge_weights(weights) * grad2d(y)
    residual = K.adjoint(K.apply(f) - z) + mu[..., None, None] * f
    assert float(residual.norm() / K.adjoint(z).norm()) < 1e-12
    torch.testing.assert_close(tikhonov(op, y, 0.0), least_squares(op, y), rtol=0, atol=1e-10)


def test_select_lambda_picks_the_grid_minimum(gen):
    op, y, f0 = _setup(gen)
    lams = [1e-6, 1e-4, 1e-2, 1.0]
    best, f_best, mse = select_lambda(lambda lam: tikhonov(op, y, lam), f0, lams)
    assert best == lams[int(np.argmin(mse))] and len(mse) == 4
    assert abs(float((f_best - f0).square().mean()) - min(mse)) < 1e-15


def test_select_lambda_skips_non_finite_solutions_with_a_warning(gen):
    op, y, f0 = _setup(gen)

    def solve(lam):
        f = tikhonov(op, y, lam)
        return f * float("nan") if lam < 1e-3 else f

    with pytest.warns(UserWarning, match=r"skipped lam = \[1e-06, 0.0001\]"):
        best, _, mse = select_lambda(solve, f0, [1e-6, 1e-4, 1e-2, 1.0])
    assert best == [1e-2, 1.0][int(np.argmin(mse[2:]))] and math.isnan(mse[0])
    with pytest.raises(PeriscopeError, match="solve: gave non-finite solutions for every lam"):
        select_lambda(solve, f0, [1e-6, 1e-4])


def test_integer_photos_are_solved_in_the_operator_dtype(gen):
    op, y, _ = _setup(gen)
    y_int = (100 * y).round().to(torch.int32)  # e.g. raw counts
    ref = NormalEquations(op, y_int.double())
    for got, lam in ((NormalEquations(op, y_int)(1e-3), 1e-3), (least_squares(op, y_int), 0.0)):
        assert got.dtype == F64
        torch.testing.assert_close(got, ref(lam), rtol=0, atol=0)
    torch.testing.assert_close(tikhonov(op, y_int, 1e-3), ref(1e-3), rtol=0, atol=0)
    f, _ = tv_fista(op, y_int, 0.01, max_iter=5, tol=0.0)
    assert f.dtype == F64
    torch.testing.assert_close(f, tv_fista(op, y_int.double(), 0.01, max_iter=5, tol=0.0)[0], rtol=0, atol=0)
    # the closed forms run in float64 whatever the dtypes: a float32 photo is fine there
    f32 = tikhonov(op, y.float(), 1e-3)
    assert f32.dtype == torch.float32
    torch.testing.assert_close(f32, tikhonov(op, y, 1e-3).float(), rtol=1e-4, atol=1e-5)


# ----------------------------------------------------------------------------------------- unrolled


def _tiny(gen):
    """A tiny float64 problem for gradient checks: 7 x 6 wall, 4 x 3 scene, one photo, two channels."""
    Hs, Ws, hs, ws = 7, 6, 4, 3
    A = torch.rand(Hs * Ws, hs * ws, generator=gen, dtype=F64)
    f0 = torch.rand(1, 2, hs, ws, generator=gen, dtype=F64)
    y = Dense(A, (Hs, Ws), (hs, ws)).apply(f0) + 0.01 * torch.randn(1, 2, Hs, Ws, generator=gen, dtype=F64)
    return A, y, (Hs, Ws), (hs, ws)


def test_unrolled_gradcheck_wrt_lambda_and_photo(gen):
    A, y, wall, scene = _tiny(gen)
    net = UnrolledTVFISTA(n_iter=6, lam=0.02, learn_lam=True, inner_iter=3, lower=None)
    op = Dense(A, wall, scene)

    def run(log_lam, photo):
        return torch.func.functional_call(net, {"log_lam": log_lam}, (op, photo))

    log_lam = net.log_lam.detach().clone().requires_grad_(True)
    assert torch.autograd.gradcheck(run, (log_lam, y.clone().requires_grad_(True)), eps=1e-6, atol=1e-6)


def test_unrolled_gradient_wrt_transport_matches_finite_differences(gen):
    A, y, wall, scene = _tiny(gen)
    net = UnrolledTVFISTA(n_iter=8, lam=0.02, inner_iter=4, sqnorm_rtol=1e-14)
    target = torch.rand(1, 2, *scene, generator=gen, dtype=F64)

    def loss(mat):
        return (net(Dense(mat, wall, scene), y) - target).square().sum()

    A_ = A.clone().requires_grad_(True)
    (grad,) = torch.autograd.grad(loss(A_), A_)
    V = torch.randn(A.shape, generator=gen, dtype=F64)
    eps = 1e-6
    with torch.no_grad():
        fd = float((loss(A + eps * V) - loss(A - eps * V)) / (2 * eps))
    assert abs(float((grad * V).sum()) - fd) <= 1e-5 * abs(fd)


def test_unrolled_checkpoint_steps_and_agreement_with_tv_fista(gen):
    A, y, wall, scene = _tiny(gen)
    op = Dense(A, wall, scene)
    plain = UnrolledTVFISTA(n_iter=10, lam=0.02, learn_lam=True, learn_step=True, inner_iter=10)
    ckpt = UnrolledTVFISTA(
        n_iter=10, lam=0.02, learn_lam=True, learn_step=True, inner_iter=10, checkpoint=True
    )
    photo = y.clone().requires_grad_(True)
    out, out_c = plain(op, photo), ckpt(op, photo)
    torch.testing.assert_close(out, out_c, rtol=0, atol=1e-14)
    g = torch.autograd.grad(out.square().sum(), [photo, plain.log_lam, plain.log_step])
    g_c = torch.autograd.grad(out_c.square().sum(), [photo, ckpt.log_lam, ckpt.log_step])
    for a, b in zip(g, g_c, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-14)
    assert float(g[2].abs().max()) > 0  # per-iteration steps are learnable
    # at initialization the steps are 1 / (1.05 L): the same iterates as tv_fista without a tolerance
    f_ref, _ = tv_fista(
        op, y, 0.02, max_iter=10, tol=0.0, inner_iter=10, inner_tol=0.0, restart=False, gram=False
    )
    torch.testing.assert_close(out.detach(), f_ref, rtol=0, atol=1e-6)


# ---------------------------------------------------------------------------------------- bad input


def test_bad_inputs_raise_naming_the_argument(gen):
    op, y, _ = _setup(gen)
    bad = y.clone()
    bad[0, 1, 2, 3] = float("nan")
    with pytest.raises(PeriscopeError, match="y: expected finite values, found 1 NaN"):
        tv_fista(op, bad, 0.01)
    bad[0, 1, 2, 3] = float("inf")
    with pytest.raises(PeriscopeError, match="y: expected finite values, found 0 NaN and 1 Inf"):
        tv_fista(op, bad, 0.01)
    with pytest.raises(PeriscopeError, match="lam: expected a finite number >= 0"):
        tv_fista(op, y, -0.1)
    with pytest.raises(PeriscopeError, match=r"y: expected shape \(B, C, 13, 11\)"):
        tv_fista(op, y[..., :-1], 0.01)
    with pytest.raises(PeriscopeError, match="weights: exclude every pair of neighbouring pixels"):
        tv_fista(op, y, 0.01, weights=torch.zeros(1, 1, H, W, dtype=F64))
    checker = ((torch.arange(H)[:, None] + torch.arange(W)) % 2).to(F64).expand(1, 1, H, W)
    with pytest.raises(PeriscopeError, match="weights: exclude every pair"):  # no two valid neighbours
        tv_fista(op, y, 0.01, weights=checker)
    with pytest.raises(PeriscopeError, match="weights: expected shape"):
        tv_fista(op, y, 0.01, weights=torch.ones(3, 1, H, W, dtype=F64))
    with pytest.raises(PeriscopeError, match="weights: expected non-negative"):
        tv_fista(op, y, 0.01, weights=-torch.ones(1, 1, H, W, dtype=F64))
    with pytest.raises(PeriscopeError, match="A_op: expected a batch shape"):
        tv_fista(Dense(torch.rand(3, H * W, h * w, dtype=F64), (H, W), (h, w)), y, 0.01)
    with pytest.raises(PeriscopeError, match="A_op: expected a LinearOperator"):
        tv_fista(op.A, y, 0.01)
    with pytest.raises(PeriscopeError, match=r"x0: expected shape \(2, 3, 7, 5\)"):
        tv_fista(op, y, 0.01, x0=torch.zeros(2, 3, 5, 7, dtype=F64))
    with pytest.raises(PeriscopeError, match="upper: expected upper > lower"):
        tv_fista(op, y, 0.01, upper=0.0)
    with pytest.raises(PeriscopeError, match="step: expected"):
        tv_fista(op, y, 0.01, step="armijo")
    with pytest.raises(PeriscopeError, match="gram: expected"):
        tv_fista(op, y, 0.01, gram="yes")
    with pytest.raises(PeriscopeError, match="max_iter: expected an integer >= 1"):
        tv_fista(op, y, 0.01, max_iter=0)
    with pytest.raises(PeriscopeError, match="non-finite at iteration"):
        tv_fista(op, y, 0.01, step=1e150, max_iter=50)
    with pytest.raises(PeriscopeError, match="t: expected finite thresholds >= 0"):
        prox_tv(y, -1.0)
    with pytest.raises(PeriscopeError, match=r"t: expected a shape broadcastable to .* \(2, 3\)"):
        prox_tv(y, torch.ones(5, dtype=F64))
    # an integer v had truncated t to an integer
    with pytest.raises(PeriscopeError, match="v: expected a floating tensor .* torch.int64"):
        prox_tv(y.round().long(), 2.5)
    with pytest.raises(PeriscopeError, match="v: expected finite values, found 1 NaN"):
        prox_tv(bad.where(bad.isfinite(), float("nan")), 0.1)
    with pytest.raises(PeriscopeError, match="x0: expected finite values"):
        UnrolledTVFISTA(3)(op, y, x0=torch.full_like(y[..., :h, :w], float("nan")))
    with pytest.raises(PeriscopeError, match="lam: expected a finite number >= 0"):
        tikhonov(op, y, -1.0)
    mismatch = "y: dtype torch.float32 differs from the operator's torch.float64; convert one of them"
    with pytest.raises(PeriscopeError, match=mismatch):
        tv_fista(op, y.float(), 0.01)
    with pytest.raises(PeriscopeError, match=mismatch):
        UnrolledTVFISTA(3)(op, y.float())
    with pytest.raises(PeriscopeError, match=mismatch):
        fit_scale(op, torch.ones(1, 3, h, w), y.float())
    with pytest.raises(PeriscopeError, match="y: expected real photos, got dtype torch.complex128"):
        least_squares(op, y.to(torch.complex128))
    nan_op = MatrixFree(lambda x: op.apply(x) * float("nan"), None, (h, w), (H, W))
    for kw in ({}, {"gram": False}, {"step": "backtracking"}):
        with pytest.raises(PeriscopeError, match="A_op: the operator returned non-finite values"):
            tv_fista(nan_op, y, 0.01, **kw)
    with pytest.raises(PeriscopeError, match=r"y: expected shape \(B, C, 13, 11\) with no empty"):
        tv_fista(op, y[:0], 0.01)
    with pytest.raises(PeriscopeError, match=r"y: expected shape \(B, C, 13, 11\) with no empty"):
        tv_fista(op, y[:, :0], 0.01)
    with pytest.raises(PeriscopeError, match="n_iter: expected an integer >= 1, got -1"):
        prox_tv(y, 0.1, n_iter=-1)
    with pytest.raises(PeriscopeError, match=r"tol: expected finite tolerances >= 0, got \[nan\]"):
        prox_tv(y, 0.1, tol=float("nan"))
    with pytest.raises(PeriscopeError, match="inner_iter: expected an integer >= 1"):
        UnrolledTVFISTA(3, inner_iter=0)
    with pytest.raises(PeriscopeError, match=r"f: expected a floating tensor of shape \(\.\.\., h, w\)"):
        tv_norm(torch.ones(5))
    with pytest.raises(PeriscopeError, match="f: expected a floating tensor .* torch.int64"):
        tv_norm(torch.ones(3, 3, dtype=torch.int64))
    with pytest.raises(PeriscopeError, match="truth: expected finite values"):
        select_lambda(lambda lam: y, y * float("nan"), [1.0])


def test_tv_beats_least_squares_and_best_tikhonov_without_inverse_crime():
    """The quality claim at small size: a 40^2 ground truth rendered with 4 x 4 sources per pixel onto
    a 252^2 wall binned to 63^2 (45 dB), reconstructed at 20^2 with 2 x 2 sources per patch; each
    baseline at its best lambda against the truth. Measured: TV 18.45 dB (lam 1e-3), Tikhonov
    16.26 dB (best of the pipeline's grid), least squares -0.02 dB."""
    from _setups import d11, pose

    from torchperiscope.geometry import area_resample
    from torchperiscope.metrics import psnr
    from torchperiscope.occluders import card
    from torchperiscope.pipeline import TIKHONOV_GRID
    from torchperiscope.simulate import builtin_scene, simulate_photo
    from torchperiscope.transport import transport_operator

    gt = builtin_scene("shapes", (40, 40))[None]
    p = pose(0.52, 0.57, 0.30)
    sim = simulate_photo(
        gt,
        d11((40, 40), (63, 63)),
        card(0.05),
        p,
        photo_resolution=(252, 252),
        quadrature=4,
        snr_db=45,
        generator=torch.Generator().manual_seed(0),
    )
    op = transport_operator(d11((20, 20), (63, 63)), card(0.05), p, quadrature=2)
    truth = area_resample(gt, (20, 20))
    tv = float(psnr(tv_fista(op, sim.photo, 1e-3, max_iter=300, tol=1e-5)[0], truth)[0])
    normal = NormalEquations(op, sim.photo)
    ls = float(psnr(normal(0.0), truth)[0])
    _, tk, _ = select_lambda(normal, truth, TIKHONOV_GRID)
    tk = float(psnr(tk, truth)[0])
    assert tv > 17.5
    assert tv >= tk + 1.5 and tv >= ls + 10.0


def test_background_nuisance_is_ignored_exactly(gen):
    """A smooth wall polynomial added to the photo changes nothing once it is a free nuisance; at
    lam = 0 TV-FISTA and the closed form agree, and lam keeps its scale (the uniform scene is
    measured before the projection)."""
    from torchperiscope.operators import polynomial_basis

    op, y, _ = _setup(gen, noise=0.02)
    poly = polynomial_basis(H, W, 2)
    b = torch.einsum("bck,khw->bchw", torch.randn(2, 3, 6, generator=gen, dtype=F64), poly)
    weights = (torch.rand(2, 1, H, W, generator=gen, dtype=F64) > 0.1).to(F64)
    common = {"weights": weights, "background": 2, "max_iter": 3000, "tol": 1e-12}
    f1, h1 = tv_fista(op, y, 0.01, **common)
    f2, h2 = tv_fista(op, y + 3 * b, 0.01, **common)
    assert h1.converged and h2.converged
    torch.testing.assert_close(f2, f1, rtol=0, atol=1e-8 * float(f1.abs().max()))
    lam_plain = tv_fista(op, y, 0.01, weights=weights, max_iter=1)[1].lam_eff
    ratio = h1.lam_eff / lam_plain  # = ||P z|| / ||z||: only the data's norm changes
    assert bool(((ratio > 0.2) & (ratio <= 1 + 1e-12)).all())
    f_ls = least_squares(op, y + b, weights, background=2)
    f0, _ = tv_fista(op, y + b, 0.0, lower=None, **{**common, "tol": 1e-14, "max_iter": 20000})
    torch.testing.assert_close(f0, f_ls, rtol=0, atol=1e-7 * float(f_ls.abs().max()))
    with pytest.raises(PeriscopeError, match="background: expected None or a polynomial degree"):
        tv_fista(op, y, 0.01, background=-1)


def test_nuisance_images_are_ignored_exactly(gen):
    """Wall images given as ``nuisance`` (one set per photo) with any amplitude per photo and
    channel change nothing, in TV-FISTA and in the closed forms."""
    op, y, _ = _setup(gen, noise=0.02)
    frames = torch.rand(2, 3, H, W, generator=gen, dtype=F64)  # e.g. each photo's ambient frame
    amp = torch.randn(2, 3, 3, generator=gen, dtype=F64)  # (photo, channel, image)
    y2 = y + torch.einsum("bck,bkhw->bchw", amp, frames)
    common = {"nuisance": frames, "max_iter": 3000, "tol": 1e-12}
    f1, h1 = tv_fista(op, y, 0.01, **common)
    f2, h2 = tv_fista(op, y2, 0.01, **common)
    assert h1.converged and h2.converged
    torch.testing.assert_close(f2, f1, rtol=0, atol=1e-8 * float(f1.abs().max()))
    n1 = NormalEquations(op, y, nuisance=frames)(1e-3)
    torch.testing.assert_close(
        NormalEquations(op, y2, nuisance=frames)(1e-3), n1, rtol=0, atol=1e-9 * float(n1.abs().max())
    )
    with pytest.raises(PeriscopeError, match="nuisance: expected shape"):
        tv_fista(op, y, 0.01, nuisance=frames[:, :, :-1])
    with pytest.raises(PeriscopeError, match="nuisance: expected batch 1 or 2"):
        tv_fista(op, y, 0.01, nuisance=torch.cat([frames, frames]))


def test_background_model_recovers_the_scene_under_lamp_light():
    """Ambient light from lamps (not a polynomial) at SBR 0.5, same camera noise (45 dB of the
    signal), the finer simulation of the quality test: differencing alone loses several dB,
    with a degree-2 nuisance the loss stays within 2 dB. Measured: 18.45 dB dark, 16.00 dB
    (background 0) and 18.10 dB (background 2) lit."""
    from _setups import d11, pose

    from torchperiscope.geometry import area_resample
    from torchperiscope.metrics import psnr
    from torchperiscope.occluders import card
    from torchperiscope.simulate import builtin_scene, simulate_photo
    from torchperiscope.transport import transport_operator

    gt = builtin_scene("shapes", (40, 40))[None]
    p = pose(0.52, 0.57, 0.30)
    kw = dict(photo_resolution=(252, 252), quadrature=4, snr_db=45)
    g = d11((40, 40), (63, 63))
    dark, lit = (
        simulate_photo(gt, g, card(0.05), p, sbr=sbr, generator=torch.Generator().manual_seed(0), **kw)
        for sbr in (None, 0.5)
    )
    op = transport_operator(d11((20, 20), (63, 63)), card(0.05), p, quadrature=2)
    truth = area_resample(gt, (20, 20))

    def score(sim, bg):
        return float(psnr(tv_fista(op, sim.photo, 1e-3, max_iter=300, tol=1e-5, background=bg)[0], truth)[0])

    ref, plain, model = score(dark, 0), score(lit, 0), score(lit, 2)
    assert model >= ref - 2.0 and model >= plain + 1.5


def test_fit_scale_is_the_least_squares_gain_with_the_nuisances_free(gen):
    """``y = A (k f) + a tilted background + 0.7 x a nuisance image``: the gains per photo and
    channel come back exactly (weights, differencing, background and nuisance as the solver sees
    them); with noise they match the closed-form weighted least squares on the explicit K."""
    op, _, f0 = _setup(gen)
    k = torch.tensor([[2.0, 3.0, 0.5], [1.5, 4.0, 1.0]], dtype=F64)
    nu = torch.rand(2, 1, H, W, generator=gen, dtype=F64)
    ramp = torch.linspace(0, 1, W, dtype=F64)
    y = op.apply(f0 * k[..., None, None]) + 0.3 + 0.2 * ramp + 0.7 * nu
    wts = 0.5 + torch.rand(1, 1, H, W, generator=gen, dtype=F64)
    got = fit_scale(op, f0, y, wts, True, 1, nu)
    assert torch.allclose(got, k, rtol=1e-10)
    noisy = y + 0.05 * torch.randn(y.shape, generator=gen, dtype=F64)
    got = fit_scale(op, f0, noisy, wts, True, 1, nu)
    T = Weighted(edge_weights(wts)) @ Differencing(H, W)  # the data transform W D
    zramp = torch.linspace(0, 1, H, dtype=F64)[:, None].expand(H, W)
    for b in range(2):
        for c in range(3):
            cols = [op.apply(f0[b, c][None, None])[0, 0], ramp.expand(H, W), zramp, nu[b, 0]]
            X = torch.stack([T.apply(q[None, None]).flatten() for q in cols], 1)
            z = T.apply(noisy[b : b + 1, c : c + 1]).flatten()
            want = torch.linalg.lstsq(X, z[:, None]).solution[0, 0]
            assert math.isclose(float(got[b, c]), float(want), rel_tol=1e-9)
    with pytest.raises(PeriscopeError, match=r"scene: expected shape \(\*, 3, 7, 5\), got \(1, 3, 5, 7\)"):
        fit_scale(op, f0[:1].mT, y)
