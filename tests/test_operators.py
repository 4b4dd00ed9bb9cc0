"""Linear operators: one conformance suite run by every operator, plus operator-specific numbers."""

import math
import warnings

import pytest
import torch
from _setups import d11, pose

from torchperiscope._checks import PeriscopeError
from torchperiscope.occluders import card, card_with_bar
from torchperiscope.operators import (
    Complement,
    Dense,
    Differencing,
    KroneckerSum,
    LinearOperator,
    MatrixFree,
    Weighted,
    compose,
    div2d,
    edge_weights,
    gaussian_blur,
    grad2d,
    polynomial_basis,
)
from torchperiscope.transport import transport_operator

H, W, h, w = 13, 11, 7, 5  # odd, non-square: transposes and off-by-ones show
B, C = 2, 3
F64 = torch.float64


def _rand(gen, *shape, dtype=F64):
    return torch.randn(*shape, generator=gen, dtype=F64).to(dtype)


def _blur(x: torch.Tensor, transpose: bool = False) -> torch.Tensor:
    """A 3 x 3 'same' blur on (..., h, w) and its exact adjoint (zero boundary)."""
    k = torch.tensor([[1.0, 2.0, 0.0], [0.5, 3.0, -1.0], [0.0, 1.0, 0.25]], dtype=x.dtype).view(1, 1, 3, 3)
    lead = x.shape[:-2]
    x4 = x.reshape(-1, 1, *x.shape[-2:])
    out = (torch.nn.functional.conv_transpose2d if transpose else torch.nn.functional.conv2d)(
        x4, k, padding=1
    )
    return out.reshape(*lead, *out.shape[-2:])


def _factories():
    """name -> builder(gen) of a float64 operator; every one runs the same conformance suite."""

    def dense(gen):
        return Dense(_rand(gen, H * W, h * w).abs(), (H, W), (h, w))

    def dense_batched(gen):
        return Dense(_rand(gen, B, H * W, h * w), (H, W), (h, w))

    def dense_per_channel(gen):
        return Dense(_rand(gen, B, C, H * W, h * w), (H, W), (h, w))

    def weighted(gen):
        return Weighted(_rand(gen, B, C, H, W).abs() * (_rand(gen, B, C, H, W) > -0.5))

    def weighted_shared(gen):
        return Weighted(_rand(gen, 1, 1, H, W).abs())

    def diff_dense(gen):
        return Differencing(H, W) @ dense(gen)

    def weighted_diff_dense(gen):
        wk = edge_weights(_rand(gen, 1, C, H, W).abs())
        return compose(Weighted(wk), Differencing(H, W), dense_batched(gen))

    def matrix_free(gen):
        return MatrixFree(_blur, lambda y: _blur(y, transpose=True), (h, w), (h, w))

    def matrix_free_autograd(gen):
        return MatrixFree(_blur, None, (h, w), (h, w))

    def dense_after_blur(gen):
        return dense(gen) @ matrix_free_autograd(gen)

    def kronecker(gen):
        return KroneckerSum(_rand(gen, 4, H, h), _rand(gen, 4, W, w))

    def kronecker_batched(gen):
        return KroneckerSum(_rand(gen, B, 4, H, h), _rand(gen, B, 4, W, w))

    def transport_card(gen):  # the separable transport of a posed card, compressed (float64)
        return transport_operator(d11((h, w), (H, W)), card(0.05), pose(0.52, 0.57, 0.30))

    def transport_card_bar_uncompressed(gen):  # two rectangles, two poses, all L terms
        p = torch.tensor([[0.52, 0.57, 0.30], [0.55, 0.6, 0.28]], dtype=F64)
        return transport_operator(d11((h, w), (H, W)), card_with_bar(0.05), p, rtol=0)

    def diff_transport(gen):  # its Gram by the Kronecker formula
        return Differencing(H, W) @ transport_card(gen)

    def uniform_weighted_diff_transport(gen):  # all pixels valid: still the Kronecker formula
        wk = edge_weights(torch.full((1, 1, H, W), 0.7, dtype=F64))
        return compose(Weighted(wk), Differencing(H, W), kronecker_batched(gen))

    def weighted_diff_transport(gen):
        wk = edge_weights(_rand(gen, 1, C, H, W).abs())
        return compose(Weighted(wk), Differencing(H, W), transport_card(gen))

    def complement(gen):  # shared: the smooth wall polynomials of degree <= 2
        return Complement(polynomial_basis(H, W, 2), (H, W))

    def complement_per_item(gen):  # per photo and channel, with a dependent vector (dropped)
        V = _rand(gen, B, C, 3, H, W)
        return Complement(torch.cat((V, V[:, :, :1] - 2 * V[:, :, 1:2]), 2), (H, W))

    def complement_diff_transport(gen):  # its Gram: the Kronecker formula minus a low-rank term
        D = Differencing(H, W)
        return compose(Complement(D.apply(polynomial_basis(H, W, 2, constant=False)), D.out_shape),
                       D, transport_card(gen))

    return {
        "complement": complement,
        "complement_per_item": complement_per_item,
        "complement_diff_transport": complement_diff_transport,
        "dense": dense,
        "dense_batched": dense_batched,
        "dense_per_channel": dense_per_channel,
        "differencing": lambda gen: Differencing(H, W),
        "weighted": weighted,
        "weighted_shared": weighted_shared,
        "diff_dense": diff_dense,
        "weighted_diff_dense": weighted_diff_dense,
        "matrix_free": matrix_free,
        "matrix_free_autograd": matrix_free_autograd,
        "dense_after_blur": dense_after_blur,
        "kronecker": kronecker,
        "kronecker_batched": kronecker_batched,
        "transport_card": transport_card,
        "transport_card_bar_uncompressed": transport_card_bar_uncompressed,
        "diff_transport": diff_transport,
        "uniform_weighted_diff_transport": uniform_weighted_diff_transport,
        "weighted_diff_transport": weighted_diff_transport,
    }


FACTORIES = _factories()


def _materialize(op: LinearOperator) -> torch.Tensor:
    """Dense reference (*batch, M, N) by applying ``op`` to every unit vector, one at a time."""
    nb = len(op.batch_shape)
    cols = []
    for j in range(op.in_size):
        e = torch.zeros(op.in_size, dtype=F64)
        e[j] = 1
        out = op.apply(e.reshape(*(1,) * nb, *op.in_shape))
        cols.append(out.expand(*op.batch_shape, *op.out_shape).reshape(*op.batch_shape, op.out_size))
    return torch.stack(cols, dim=-1)


def check_linear_operator(op: LinearOperator, gen: torch.Generator) -> None:
    """The conformance suite: shapes, batching, dtype, no mutation, adjoint, autograd, gram, sqnorm."""
    x = _rand(gen, B, C, *op.in_shape)
    yv = _rand(gen, B, C, *op.out_shape)
    x0, y0 = x.clone(), yv.clone()
    Ax, Aty = op.apply(x), op.adjoint(yv)
    # shapes, and inputs untouched
    assert Ax.shape == (B, C, *op.out_shape) and Aty.shape == (B, C, *op.in_shape)
    assert torch.equal(x, x0) and torch.equal(yv, y0)
    # adjoint, relative to the Cauchy-Schwarz scale, float64
    lhs, rhs = (Ax * yv).sum(), (x * Aty).sum()
    assert abs(float(lhs - rhs)) <= 1e-10 * float(Ax.norm() * yv.norm())
    # linearity
    x2 = _rand(gen, B, C, *op.in_shape)
    torch.testing.assert_close(op.apply(2.5 * x - x2), 2.5 * Ax - op.apply(x2), rtol=1e-12, atol=1e-12)
    # extra leading dims broadcast like torch: (2, B, C, ...) == stack of (B, C, ...)
    Ax2 = op.apply(torch.stack((x, x2)))
    torch.testing.assert_close(Ax2, torch.stack((Ax, op.apply(x2))), rtol=1e-12, atol=1e-12)
    # batching: channel by channel (every operator here is per-item along C) equals the whole stack
    if not op.batch_shape or op.batch_shape[1] == 1:
        per_channel = torch.cat([op.apply(x[:, c : c + 1]) for c in range(C)], dim=1)
        torch.testing.assert_close(per_channel, Ax, rtol=1e-12, atol=1e-12)
    # gram, and autograd's gradient of 1/2 |A x|^2 equals the explicit adjoint (torchkbnufft test)
    xg = x.clone().requires_grad_(True)
    (0.5 * op.apply(xg).square().sum()).backward()
    torch.testing.assert_close(xg.grad, op.adjoint(Ax), rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(op.gram(x), op.adjoint(Ax), rtol=1e-12, atol=1e-12)
    # dtype follows the operator: float32 in, float32 out, close to float64
    op32 = op.to(torch.float32)
    out32 = op32.apply(x.float())
    assert out32.dtype == torch.float32 and op32.adjoint(yv.float()).dtype == torch.float32
    assert float((out32.double() - Ax).norm() / Ax.norm()) < 1e-5
    # explicit Gram (chunked) and largest eigenvalue against a dense reference eigen solve
    mat = _materialize(op)
    ref_gram = mat.mT @ mat
    torch.testing.assert_close(op.gram_matrix(chunk=4), ref_gram, rtol=1e-12, atol=1e-10)
    torch.testing.assert_close(op.gram_matrix(), ref_gram, rtol=1e-12, atol=1e-10)
    ref_sqnorm = torch.linalg.eigvalsh(ref_gram)[..., -1]
    est = op.sqnorm(rtol=1e-13, max_iter=5000)
    assert est.dtype == F64 and est.shape == op.batch_shape
    torch.testing.assert_close(est, ref_sqnorm, rtol=1e-8, atol=0)
    # power iteration approaches from below; a loose tolerance stays within the 1.05 safety margin
    loose = op.sqnorm()
    assert bool((loose <= ref_sqnorm * (1 + 1e-10)).all() and (loose * 1.05 >= ref_sqnorm).all())


@pytest.mark.parametrize("name", list(FACTORIES))
def test_conformance(name, gen):
    check_linear_operator(FACTORIES[name](gen), gen)


def test_grad2d_values_and_div_adjoint(gen):
    x = torch.arange(12, dtype=F64).reshape(4, 3) ** 2  # rows 0..3 (top..bottom), columns 0..2
    g = grad2d(x)
    torch.testing.assert_close(g[0, 1], torch.tensor([7.0, 9.0, 0.0], dtype=F64))  # x[1, c + 1] - x[1, c]
    torch.testing.assert_close(g[1, :, 0], torch.tensor([9.0, 27.0, 45.0, 0.0], dtype=F64))  # next row
    assert torch.equal(g[0, :, -1], torch.zeros(4, dtype=F64)) and torch.equal(
        g[1, -1], torch.zeros(3, dtype=F64)
    )
    f, p = _rand(gen, B, C, h, w), _rand(gen, B, C, 2, h, w)
    lhs, rhs = (grad2d(f) * p).sum(), -(f * div2d(p)).sum()
    assert abs(float(lhs - rhs)) <= 1e-10 * float(grad2d(f).norm() * p.norm())


def test_gaussian_blur_is_self_adjoint_and_keeps_the_interior_mean(gen):
    f, p = _rand(gen, B, C, h, w), _rand(gen, B, C, h, w)
    lhs, rhs = (gaussian_blur(f, 1.3) * p).sum(), (f * gaussian_blur(p, 1.3)).sum()
    assert abs(float(lhs - rhs)) <= 1e-12 * float(f.norm() * p.norm())
    assert gaussian_blur(f, 0.0) is f
    delta = torch.zeros(21, 21, dtype=F64)
    delta[10, 10] = 1
    out = gaussian_blur(delta, 2.0)  # truncated at 3 sd = 6 pixels: inside the image, mass kept
    torch.testing.assert_close(out.sum(), torch.tensor(1.0, dtype=F64), rtol=1e-14, atol=0)
    assert float(out[10, 10]) == pytest.approx(float(out.max())) and float(out[10, 3]) == 0.0
    assert float(out[10, 9]) / float(out[10, 10]) == pytest.approx(math.exp(-1 / 8), rel=1e-12)
    with pytest.raises(PeriscopeError, match="sigma"):
        gaussian_blur(f, -1.0)


def test_differencing_cancels_constant_background_and_norm_below_8(gen):
    D = Differencing(H, W)
    assert float(D.apply(torch.full((1, 1, H, W), 3.7, dtype=F64)).abs().max()) == 0.0
    assert 7.5 < float(D.sqnorm(rtol=1e-12)) < 8.0


def test_edge_weights_drop_every_difference_of_an_excluded_pixel():
    m = torch.ones(1, 1, 4, 3, dtype=F64)
    m[0, 0, 1, 1] = 0  # an interior pixel with 4 neighbours
    we = edge_weights(m)
    # 4 differences touch it: (1,0)->(1,1), (1,1)->(1,2), (0,1)->(1,1), (1,1)->(2,1)
    valid = torch.ones(2, 4, 3, dtype=F64)
    valid[0, :, -1] = 0
    valid[1, -1, :] = 0
    assert float(valid.sum() - we.sum()) == 4.0
    assert float(we[0, 0, 0, 1, 0]) == 0 and float(we[0, 0, 0, 1, 1]) == 0
    assert float(we[0, 0, 1, 0, 1]) == 0 and float(we[0, 0, 1, 1, 1]) == 0
    # the weighted difference of a photo ignores whatever the excluded pixel holds
    y = torch.rand(1, 1, 4, 3, dtype=F64)
    y2 = y.clone()
    y2[0, 0, 1, 1] = 1e6
    torch.testing.assert_close(we * grad2d(y), we * grad2d(y2))


def test_dense_matches_flattening_convention(gen):
    A = _rand(gen, H * W, h * w)
    scene = _rand(gen, B, C, h, w)
    photo = Dense(A, (H, W), (h, w)).apply(scene)
    # photo.flatten(-2) = A @ scene.flatten(-2); pixel (iz, ix) is row iz * W + ix
    torch.testing.assert_close(photo.flatten(-2), scene.flatten(-2) @ A.T)
    iz, ix, r, c = 4, 9, 5, 2
    assert abs(float(photo[1, 2, iz, ix] - (A[iz * W + ix] * scene[1, 2].flatten()).sum())) < 1e-12
    assert float(A[iz * W + ix, r * w + c]) == float(A.reshape(H, W, h, w)[iz, ix, r, c])


def test_sqnorm_is_differentiable_wrt_the_matrix(gen):
    # positive, like a transport matrix: a clear eigengap, so the eigenvector converges too
    A = _rand(gen, H * W, h * w).abs().requires_grad_(True)
    V = _rand(gen, H * W, h * w)
    (grad,) = torch.autograd.grad(Dense(A, (H, W), (h, w)).sqnorm(rtol=1e-14, max_iter=5000), A)
    eps = 1e-6
    with torch.no_grad():
        plus = Dense(A + eps * V, (H, W), (h, w)).sqnorm(rtol=1e-14, max_iter=5000)
        minus = Dense(A - eps * V, (H, W), (h, w)).sqnorm(rtol=1e-14, max_iter=5000)
    fd = float((plus - minus) / (2 * eps))
    assert abs(float((grad * V).sum()) - fd) <= 1e-6 * abs(fd)


def test_sqnorm_warns_when_not_converged():
    """Two nearly equal top eigenvalues and a 2-iteration cap: the value is a lower bound, said so."""
    A = torch.diag(torch.tensor([1.0, 0.999, 0.998, 0.997, 0.996, 0.5], dtype=torch.float64))
    op = Dense(A, (6,), (6,))
    with pytest.warns(UserWarning, match=r"sqnorm: 1 of 1 item\(s\) not converged .* in 2 iterations"):
        low = op.sqnorm(rtol=1e-12, max_iter=2)
    assert float(low) <= 1.0
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert abs(float(op.sqnorm(rtol=1e-12, max_iter=5000)) - 1.0) < 1e-10


def test_composition_order_and_repr(gen):
    A = Dense(_rand(gen, H * W, h * w), (H, W), (h, w))
    D = Differencing(H, W)
    op = D @ A
    assert op.in_shape == (h, w) and op.out_shape == (2, H, W)
    x = _rand(gen, 1, 1, h, w)
    torch.testing.assert_close(compose(D, A).apply(x), D.apply(A.apply(x)))
    assert "Differencing" in repr(op) and "Dense" in repr(op)


def test_bad_inputs_name_the_argument(gen):
    with pytest.raises(PeriscopeError, match=r"A: expected \(\.\.\., M, N\) = \(\.\.\., 143, 35\)"):
        Dense(torch.zeros(143, 36), (H, W), (h, w))
    with pytest.raises(PeriscopeError, match="A: expected finite"):
        Dense(torch.full((143, 35), float("nan")), (H, W), (h, w))
    with pytest.raises(PeriscopeError, match="inner: expected out_shape"):
        Differencing(H + 1, W) @ Dense(torch.zeros(143, 35), (H, W), (h, w))
    with pytest.raises(PeriscopeError, match="x: expected shape"):
        Differencing(H, W).apply(torch.zeros(1, 1, W, H))
    with pytest.raises(PeriscopeError, match="w: expected non-negative"):
        Weighted(-torch.ones(1, 1, H, W))
    with pytest.raises(PeriscopeError, match="batch_shape"):
        MatrixFree(_blur, None, (h, w), (h, w), batch_shape=(2,))
    with pytest.raises(PeriscopeError, match="ops: expected at least one"):
        compose()
    A = Dense(_rand(gen, H * W, h * w), (H, W), (h, w))
    K = KroneckerSum(_rand(gen, 2, H, h, dtype=torch.float32), _rand(gen, 2, W, w, dtype=torch.float32))
    mismatch = "dtype torch.float32 differs from the operator's torch.float64; convert one of them"
    with pytest.raises(PeriscopeError, match="x: " + mismatch):
        A.apply(torch.zeros(1, 1, h, w))
    with pytest.raises(PeriscopeError, match="y: " + mismatch):
        A.adjoint(torch.zeros(1, 1, H, W))
    with pytest.raises(PeriscopeError, match="x: dtype torch.float64 differs .* torch.float32"):
        K.apply(torch.zeros(1, 1, h, w, dtype=F64))
    for chunk in (0, -1, 2.5):
        with pytest.raises(PeriscopeError, match=f"chunk: expected None or an integer >= 1, got {chunk}"):
            A.gram_matrix(chunk=chunk)
    with pytest.raises(PeriscopeError, match="max_iter: expected an integer >= 1, got 0"):
        A.sqnorm(max_iter=0)
    with pytest.raises(PeriscopeError, match="rtol: expected a finite number >= 0"):
        A.sqnorm(rtol=float("nan"))
    with pytest.raises(PeriscopeError, match="sqnorm: the operator returned non-finite values"):
        MatrixFree(lambda x: A.apply(x) * float("nan"), None, (h, w), (H, W)).sqnorm()
    with pytest.raises(PeriscopeError, match=r"x: expected shape \(\.\.\., H, W\), got \(5,\)"):
        grad2d(torch.zeros(5))
    with pytest.raises(PeriscopeError, match=r"w: expected shape \(\.\.\., H, W\), got \(5,\)"):
        edge_weights(torch.ones(5))
    with pytest.raises(PeriscopeError, match="sigma: expected a kernel radius 3 sigma <= 10 x .* side 13"):
        gaussian_blur(torch.zeros(1, 1, H, W), 1e300)
    with pytest.raises(PeriscopeError, match="sigma: expected a finite number >= 0, got nan"):
        gaussian_blur(torch.zeros(1, 1, H, W), float("nan"))
    Ab = Dense(_rand(gen, 3, H * W, h * w), (H, W), (h, w))  # batch (3, 1)
    with pytest.raises(PeriscopeError, match=r"x: leading dims \(2, 1\) do not broadcast with .* \(3, 1\)"):
        Ab.apply(torch.zeros(2, 1, h, w, dtype=F64))
    with pytest.raises(PeriscopeError, match=r"y: leading dims \(2, 3\) do not broadcast"):
        Ab.adjoint(torch.zeros(2, 3, H, W, dtype=F64))


def test_sqnorm_of_a_float32_matrix_free_operator(gen):
    """A :class:`MatrixFree` of float32-only callables that declares its dtype: the power iteration
    runs in it (before: float64 vectors met the float32 matrix deep in torch)."""
    A32 = _rand(gen, H * W, h * w, dtype=torch.float32)
    op = MatrixFree(
        lambda x: (x.flatten(-2) @ A32.T).unflatten(-1, (H, W)), None, (h, w), (H, W), dtype=torch.float32
    )
    got = op.sqnorm(rtol=1e-7)
    assert got.dtype == F64
    exact = torch.linalg.matrix_norm(A32.double(), 2) ** 2
    torch.testing.assert_close(got, exact, rtol=1e-5, atol=0)


def test_kronecker_sum_matches_kron_and_compresses_to_its_rank(gen):
    Fz, Ex = _rand(gen, B, 5, H, h), _rand(gen, B, 5, W, w)
    Fz[:, 3:] = Fz[:, :2] * 2.0  # terms 3, 4 repeat the z-factors of 0, 1: Kronecker rank 3
    Ex[:, 3:] = Ex[:, :2]
    op = KroneckerSum(Fz, Ex)
    A = torch.stack([sum(torch.kron(Fz[b, k], Ex[b, k]) for k in range(5)) for b in range(B)])
    x = _rand(gen, B, C, h, w)
    ref = (A[:, None] @ x.flatten(-2)[..., None]).reshape(B, C, H, W)
    torch.testing.assert_close(op.apply(x), ref, rtol=1e-12, atol=1e-12)
    small = op.compress(1e-12)
    assert small.n_terms == 3 and small.batch_shape == (B, 1)
    torch.testing.assert_close(small.apply(x), ref, rtol=1e-10, atol=1e-10)
    # truncation: the error is the dropped singular values' share, at most rtol in Frobenius norm
    loose = KroneckerSum(_rand(gen, 6, H, h), _rand(gen, 6, W, w)).compress(0.3)
    full = KroneckerSum(loose.Fz, loose.Ex).compress(0.0)
    assert loose.n_terms < 6 and full.n_terms == loose.n_terms
    assert op.cost() == 5 * min(h * w * W + H * h * W, H * h * w + H * w * W)


def test_differenced_kronecker_gram_takes_the_formula(gen, monkeypatch):
    op = compose(
        Weighted(edge_weights(torch.ones(1, 1, H, W, dtype=F64))),
        Differencing(H, W),
        KroneckerSum(_rand(gen, 4, H, h), _rand(gen, 4, W, w)),
    )
    ref = op.gram_matrix(chunk=7)  # chunk is ignored by the formula
    monkeypatch.setattr(LinearOperator, "gram_matrix", lambda *a, **k: pytest.fail("column by column"))
    torch.testing.assert_close(op.gram_matrix(), ref, rtol=0, atol=0)
    mat = _materialize(op)
    torch.testing.assert_close(ref, mat.mT @ mat, rtol=1e-12, atol=1e-10)


def test_kronecker_sum_bad_input():
    with pytest.raises(PeriscopeError, match="Ex: expected the leading dims"):
        KroneckerSum(torch.zeros(3, H, h), torch.zeros(2, W, w))
    with pytest.raises(PeriscopeError, match="Fz: expected shape"):
        KroneckerSum(torch.zeros(H, h), torch.zeros(W, w))
    with pytest.raises(PeriscopeError, match=r"Fz: expected .* with no empty dimension, got \(0, 3, 4\)"):
        KroneckerSum(torch.zeros(0, 3, 4), torch.zeros(0, 5, 6))
    with pytest.raises(PeriscopeError, match="rtol"):
        KroneckerSum(torch.zeros(3, H, h), torch.zeros(3, W, w)).compress(-1.0)


def test_complement_projects_out_its_span(gen):
    V = _rand(gen, 2, 3, 4, H, W)
    V[:, :, 3] = V[:, :, 0] + V[:, :, 1]  # dependent: the rank is 3
    P = Complement(V, (H, W))
    assert int((P.Q.norm(dim=-2) > 0.5).sum(-1).min()) == 3
    x = _rand(gen, 2, 3, H, W)
    Px = P.apply(x)
    torch.testing.assert_close(P.apply(Px), Px, rtol=0, atol=1e-12)  # idempotent
    assert float(P.apply(V.movedim(2, 0)).abs().max()) < 1e-12  # the span is annihilated
    assert float((Px * V.movedim(2, 0)).sum((-2, -1)).abs().max()) < 1e-12  # residual orthogonal to it
    with pytest.raises(PeriscopeError, match="basis: expected shape"):
        Complement(torch.zeros(3, H, W + 1), (H, W))
    with pytest.raises(PeriscopeError, match="basis: expected finite"):
        Complement(torch.full((3, H, W), float("nan")), (H, W))
    with pytest.raises(PeriscopeError, match=r"basis: expected shape \(\*batch, k, 4, 4\) with no empty"):
        Complement(torch.zeros(0, 4, 4), (4, 4))


def test_complement_gram_keeps_the_kronecker_formula(gen, monkeypatch):
    op = FACTORIES["complement_diff_transport"](gen)
    ref = _materialize(op)
    monkeypatch.setattr(LinearOperator, "gram_matrix", lambda *a, **k: pytest.fail("column by column"))
    torch.testing.assert_close(op.gram_matrix(), ref.mT @ ref, rtol=1e-12, atol=1e-10)
