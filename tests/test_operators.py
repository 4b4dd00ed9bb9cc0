"""Linear operators: one conformance suite run by every operator, plus operator-specific numbers."""

import pytest
import torch

from torchperiscope._checks import PeriscopeError
from torchperiscope.operators import (
    Dense,
    Differencing,
    LinearOperator,
    MatrixFree,
    Weighted,
    compose,
    div2d,
    edge_weights,
    grad2d,
)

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

    return {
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
