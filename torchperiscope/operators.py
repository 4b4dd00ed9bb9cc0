"""Linear operators on batched images: one small abstraction used by every solver.

An operator maps tensors of shape ``(*lead, *in_shape)`` to ``(*lead, *out_shape)``. The leading
dims broadcast right-aligned against the operator's own ``batch_shape``, which is ``()`` (shared by
every photo and channel) or ``(B | 1, C | 1)`` (varies per photo and/or colour channel), so images
are ``(B, C, h, w)`` as everywhere in torchperiscope. Operators are plain Python objects holding
tensors (no ``nn.Module``): they are rebuilt cheaply, e.g. once per occluder pose, and autograd flows
through the tensors they hold, so ``Dense(A(theta), ...)`` passes gradients to ``theta``.

Algebra: :meth:`LinearOperator.apply`, :meth:`~LinearOperator.adjoint`, :meth:`~LinearOperator.gram`
(``A^T A x``), :meth:`~LinearOperator.sqnorm` (largest eigenvalue of ``A^T A``), ``A @ B``
(composition), :meth:`~LinearOperator.gram_matrix` (the explicit ``N x N`` matrix ``A^T A``, cheap
per iteration when ``N << M``), :meth:`~LinearOperator.cost` (multiply-adds of one application to
one image: the estimate solvers use to choose between the operator and its explicit Gram).

Example:
    >>> import torch
    >>> gen = torch.Generator().manual_seed(0)
    >>> A = torch.rand(13 * 11, 7 * 5, generator=gen, dtype=torch.float64)  # wall 13 x 11, scene 7 x 5
    >>> op = Differencing(13, 11) @ Dense(A, (13, 11), (7, 5))
    >>> op.apply(torch.rand(2, 3, 7, 5, generator=gen, dtype=torch.float64)).shape
    torch.Size([2, 3, 2, 13, 11])
    >>> bool(op.sqnorm() <= torch.linalg.eigvalsh(op.gram_matrix()).max() * (1 + 1e-9))
    True
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable, Sequence

import torch

from torchperiscope._checks import PeriscopeError, check_finite, check_int, check_positive

__all__ = [
    "LinearOperator",
    "Dense",
    "MatrixFree",
    "KroneckerSum",
    "Differencing",
    "Weighted",
    "Complement",
    "Composition",
    "compose",
    "grad2d",
    "div2d",
    "edge_weights",
    "gaussian_blur",
    "polynomial_basis",
]

_CHUNK_ELEMENTS = 2**23  # per-chunk budget (elements) of the intermediates in gram_matrix


def _check_image(x, name: str) -> None:
    """Raise unless ``x`` is a tensor of images (..., H, W)."""
    if not isinstance(x, torch.Tensor) or x.ndim < 2:
        got = tuple(x.shape) if isinstance(x, torch.Tensor) else type(x).__name__
        raise PeriscopeError(f"{name}: expected shape (..., H, W), got {got}")


def grad2d(x: torch.Tensor) -> torch.Tensor:
    """Forward differences of ``x`` (..., H, W) -> (..., 2, H, W), Neumann boundary.

    Component 0 is ``x[..., r, c + 1] - x[..., r, c]`` (towards +x), component 1 is
    ``x[..., r + 1, c] - x[..., r, c]`` (towards the next row, i.e. downwards, -z). The last column
    of component 0 and the last row of component 1 have no neighbour and are zero.
    """
    _check_image(x, "x")
    g = x.new_zeros(*x.shape[:-2], 2, *x.shape[-2:])
    g[..., 0, :, :-1] = x[..., :, 1:] - x[..., :, :-1]
    g[..., 1, :-1, :] = x[..., 1:, :] - x[..., :-1, :]
    return g


def div2d(p: torch.Tensor) -> torch.Tensor:
    """Discrete divergence (..., 2, H, W) -> (..., H, W), the negative adjoint of :func:`grad2d`.

    Entries of ``p`` in the zeroed last column (component 0) / last row (component 1) are ignored.
    """
    px, pz = p[..., 0, :, :-1], p[..., 1, :-1, :]
    div = torch.nn.functional.pad(px, (0, 1))  # div[r, c] = px[r, c] - px[r, c-1] + pz[r, c] - pz[r-1, c]
    div[..., :, 1:] -= px
    div[..., :-1, :] += pz
    div[..., 1:, :] -= pz
    return div


def edge_weights(w: torch.Tensor) -> torch.Tensor:
    """Per-pixel weights (..., H, W) -> weights of the differences of :func:`grad2d` (..., 2, H, W).

    A difference gets the product of its two pixels' weights: with a 0/1 validity mask, a
    difference counts iff both pixels are valid, so an excluded (e.g. saturated) pixel removes every
    difference it takes part in instead of being fitted as zero. The zeroed last column/row get 0.
    """
    _check_image(w, "w")
    wx = torch.nn.functional.pad(w[..., :, 1:] * w[..., :, :-1], (0, 1))
    wz = torch.nn.functional.pad(w[..., 1:, :] * w[..., :-1, :], (0, 0, 0, 1))
    return torch.stack((wx, wz), dim=-3)


def _broadcast_shapes(*shapes: Sequence[int]) -> tuple[int, ...]:
    """``torch.broadcast_shapes`` without its first-call cost (it imports sympy: ~0.4 s)."""
    n = max((len(s) for s in shapes), default=0)
    out = [1] * n
    for s in shapes:
        for i, d in enumerate(s, n - len(s)):
            if d != 1:
                if out[i] not in (1, d):
                    raise PeriscopeError(f"shapes {[tuple(s) for s in shapes]} do not broadcast")
                out[i] = d
    return tuple(out)


def _batch_shape(shape: Sequence[int], name: str) -> tuple[int, ...]:
    shape = tuple(int(s) for s in shape)
    if len(shape) not in (0, 2):
        raise PeriscopeError(f"{name}: expected a batch shape () or (B | 1, C | 1), got {shape}")
    return shape


def _check_trailing(x, shape: tuple[int, ...], name: str, dtype: torch.dtype | None = None) -> None:
    """Raise unless ``x`` is a tensor whose trailing dims equal ``shape`` (any leading batch dims)
    and, if given, whose dtype is ``dtype``."""
    k = len(shape)
    if not isinstance(x, torch.Tensor) or x.ndim < k or tuple(x.shape[x.ndim - k :]) != tuple(shape):
        got = tuple(x.shape) if isinstance(x, torch.Tensor) else type(x).__name__
        raise PeriscopeError(f"{name}: expected shape (..., {', '.join(map(str, shape))}), got {got}")
    if dtype is not None and x.dtype != dtype:
        raise PeriscopeError(
            f"{name}: dtype {x.dtype} differs from the operator's {dtype}; convert one of them"
        )


class LinearOperator:
    """A linear map from ``(*lead, *in_shape)`` to ``(*lead, *out_shape)`` (see the module docs).

    Subclasses implement :meth:`apply` and :meth:`adjoint` (and :meth:`to` when they hold tensors);
    everything else derives from those. ``dtype``/``device`` are those of the held tensors (``None``
    for operators that hold none and follow their input); with ``exact_dtype`` (operators that
    multiply by their tensors) the input's dtype must be ``dtype``.
    """

    exact_dtype = False

    def __init__(
        self,
        in_shape: Sequence[int],
        out_shape: Sequence[int],
        batch_shape: Sequence[int] = (),
        dtype: torch.dtype | None = None,
        device: torch.device | None = None,
    ):
        self.in_shape = tuple(int(s) for s in in_shape)
        self.out_shape = tuple(int(s) for s in out_shape)
        self.batch_shape = _batch_shape(batch_shape, "batch_shape")
        self.dtype = dtype
        self.device = device

    @property
    def in_size(self) -> int:
        return math.prod(self.in_shape)

    @property
    def out_size(self) -> int:
        return math.prod(self.out_shape)

    def apply(self, x: torch.Tensor) -> torch.Tensor:
        """``A x``: (*lead, *in_shape) -> (*lead, *out_shape)."""
        raise NotImplementedError

    def adjoint(self, y: torch.Tensor) -> torch.Tensor:
        """``A^T y``: (*lead, *out_shape) -> (*lead, *in_shape)."""
        raise NotImplementedError

    def gram(self, x: torch.Tensor) -> torch.Tensor:
        """``A^T A x``: (*lead, *in_shape) -> (*lead, *in_shape)."""
        return self.adjoint(self.apply(x))

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        return self.apply(x)

    def cost(self) -> int:
        """Multiply-adds of one :meth:`apply` (or :meth:`adjoint`) to one image, an estimate.

        The default is that of an explicit matrix, ``in_size * out_size``; operators with a cheaper
        structure say so. Solvers compare it with the ``N^2`` of an explicit Gram per iteration.
        """
        return self.in_size * self.out_size

    def __matmul__(self, other: LinearOperator) -> Composition:
        return Composition(self, other)

    def to(
        self, dtype: torch.dtype | None = None, device: torch.device | str | None = None
    ) -> LinearOperator:
        """The same operator with its tensors cast (a no-op for operators holding none)."""
        return self

    def _check_in(self, x: torch.Tensor, name: str = "x") -> None:
        _check_trailing(x, self.in_shape, name, self.dtype if self.exact_dtype else None)
        self._check_lead(x.shape[: x.ndim - len(self.in_shape)], name)

    def _check_out(self, y: torch.Tensor, name: str = "y") -> None:
        _check_trailing(y, self.out_shape, name, self.dtype if self.exact_dtype else None)
        self._check_lead(y.shape[: y.ndim - len(self.out_shape)], name)

    def _check_lead(self, lead: tuple[int, ...], name: str) -> None:
        """Raise unless an input's leading dims broadcast with the operator's batch shape."""
        n = min(len(lead), len(self.batch_shape))
        for a, b in zip(lead[len(lead) - n :], self.batch_shape[len(self.batch_shape) - n :], strict=True):
            if 1 not in (a, b) and a != b:
                raise PeriscopeError(
                    f"{name}: leading dims {tuple(lead)} do not broadcast with the operator's batch "
                    f"{tuple(self.batch_shape)}"
                )

    def sqnorm(
        self, *, rtol: float = 1e-6, max_iter: int = 1000, generator: torch.Generator | None = None
    ) -> torch.Tensor:
        """Largest eigenvalue of ``A^T A`` (= ||A||_2^2), float64, shape ``batch_shape``.

        Block power iteration (subspace iteration with Rayleigh-Ritz) on 4 vectors, in float64 (the
        operator is cast with :meth:`to`; one that keeps a declared ``dtype``, e.g. a
        :class:`MatrixFree` of float32 callables, is iterated in it), from one random start shared by
        the batch items. Each item stops when its top Ritz value changes by at most ``rtol`` relative,
        so an item's value does not depend on the rest of the batch. A block rather than a single
        vector: one vector with little weight on the top eigenvector stalls at the second eigenvalue,
        and the relative change cannot tell (the block converges like ``(lambda_5 / lambda_1)^2`` per
        step, at little extra cost for a matrix). Power iteration approaches the eigenvalue from
        below: divide step sizes by a margin (e.g. ``1.05 * L``). The final Rayleigh quotient is
        evaluated with autograd on, so the result is differentiable with respect to the operator's
        tensors (derivative of a simple top eigenvalue). Warns when an item has not converged after
        ``max_iter`` iterations.
        """
        check_positive(rtol, "rtol", strict=False)
        check_int(max_iter, "max_iter")
        op = self.to(torch.float64)
        dt = torch.float64 if op.dtype in (None, torch.float64) else op.dtype
        device = self.device if self.device is not None else torch.device("cpu")
        gen = generator if generator is not None else torch.Generator().manual_seed(0)
        n, bs, k = self.in_size, self.batch_shape, min(4, self.in_size)
        per_item = (*bs, *(1,) * len(self.in_shape))  # broadcasts a (*bs) mask over (k, *bs, *in_shape)

        def flat(X):  # (k, *bs, *in_shape) -> (*bs, k, n)
            return X.reshape(k, *bs, n).movedim(0, -2)

        def orth(X):  # orthonormal basis of the block's span, same layout
            Q = torch.linalg.qr(flat(X).mT).Q.mT
            return Q.movedim(-2, 0).reshape(k, *bs, *self.in_shape)

        def ritz(X):  # top Ritz value and vector of span(X): (*bs), (*bs, *in_shape)
            val, vec = torch.linalg.eigh(flat(X) @ flat(op.gram(X)).mT)
            top = (vec[..., -1:].mT @ flat(X)).squeeze(-2)
            return val[..., -1], top.reshape(*bs, *self.in_shape)

        X = torch.randn(k, *(1,) * len(bs), *self.in_shape, generator=gen, dtype=torch.float64)
        X = orth(X.to(device=device, dtype=dt).expand(k, *bs, *self.in_shape))
        lam = torch.zeros(bs, dtype=torch.float64, device=device)
        done = torch.zeros(bs, dtype=torch.bool, device=device)
        with torch.no_grad():
            for _ in range(max_iter):
                GX = op.gram(X)
                if not bool(torch.isfinite(GX).all()):
                    raise PeriscopeError(f"sqnorm: the operator returned non-finite values ({self!r})")
                val = torch.linalg.eigvalsh(flat(X) @ flat(GX).mT)[..., -1]
                done_new = done | ((val - lam).abs() <= rtol * val.abs())
                lam = torch.where(done, lam, val)
                X = torch.where(done_new.reshape(per_item), X, orth(GX))
                done = done_new
                if bool(done.all()):
                    break
            else:
                warnings.warn(
                    f"sqnorm: {int((~done).sum())} of {done.numel()} item(s) not converged to rtol "
                    f"{rtol:g} in {max_iter} iterations; the value is a lower bound of ||A||^2",
                    stacklevel=2,
                )
            v = ritz(X)[1]
        return op.apply(v).square().sum(tuple(range(-len(self.out_shape), 0))).double().expand(bs)

    def _apply_basis(self, start: int, stop: int, nb: int) -> torch.Tensor:
        """``A e_j`` for ``start <= j < stop``: (stop - start, *batch, *out_shape), ``nb`` batch dims."""
        dtype = self.dtype if self.dtype is not None else torch.float64
        e = torch.zeros(stop - start, self.in_size, dtype=dtype, device=self.device)
        e[:, start:stop].fill_diagonal_(1)
        return self.apply(e.reshape(stop - start, *(1,) * nb, *self.in_shape))

    def _adjoint_tail(self, y: torch.Tensor, start: int) -> torch.Tensor:
        """Entries ``start:`` of the flattened ``A^T y``: (*lead, N - start)."""
        g = self.adjoint(y)
        return g.reshape(*g.shape[: g.ndim - len(self.in_shape)], -1)[..., start:]

    def gram_matrix(self, *, chunk: int | None = None) -> torch.Tensor:
        """The explicit Gram matrix ``A^T A``: (*batch_shape, N, N) with ``N = prod(in_shape)``.

        Built from ``A^T (A e_j)`` over chunks of ``chunk`` unit vectors (default: bounded memory),
        lower block triangle only, then mirrored. For a :class:`Dense` factor the columns ``A e_j``
        are read off and only the needed rows of ``A^T`` multiply, so the cost is half an
        ``N x M x N`` product. Entry ``[..., i, j]`` is ``(A^T A e_j)_i`` (in-shape flattened
        row-major).
        """
        n, nb, bs = self.in_size, len(self.batch_shape), self.batch_shape
        check_int(chunk, "chunk", optional=True)
        if chunk is None:
            per = max(self.in_size, self.out_size) * 2 * max(1, math.prod(bs))
            chunk = max(1, min(n, _CHUNK_ELEMENTS // per))
        G = None
        for start in range(0, n, chunk):
            stop = min(n, start + chunk)
            tail = self._adjoint_tail(self._apply_basis(start, stop, nb), start)  # (k, *bs?, n - start)
            tail = tail.expand(stop - start, *bs, n - start).movedim(0, -1)
            if G is None:
                G = tail.new_zeros(*bs, n, n)
            G[..., start:, start:stop] = tail
        return G.tril() + G.tril(-1).mT

    def _gram_after(self, outer: list[LinearOperator]) -> torch.Tensor | None:
        """The explicit Gram of ``compose(*outer, self)`` by a structured formula, or None (then
        :meth:`gram_matrix` goes column by column)."""
        return None

    def __repr__(self) -> str:
        batch = f", batch_shape={self.batch_shape}" if self.batch_shape else ""
        return f"{type(self).__name__}(in_shape={self.in_shape}, out_shape={self.out_shape}{batch})"


class Dense(LinearOperator):
    """An explicit transport matrix acting on scenes (B, C, h, w) -> photos (B, C, H, W).

    ``A`` is (M, N) (shared by the batch), (B, M, N) (one per photo, shared by the channels) or
    (B, C, M, N) (per photo and channel), with ``M = H * W`` and ``N = h * w`` flattened row-major:
    ``photo.flatten(-2) = A @ scene.flatten(-2)``. The input's dtype must match ``A``'s (use
    :meth:`to`).
    """

    exact_dtype = True

    def __init__(self, A: torch.Tensor, wall_shape: Sequence[int], scene_shape: Sequence[int]):
        if not isinstance(A, torch.Tensor) or A.ndim not in (2, 3, 4):
            got = tuple(A.shape) if isinstance(A, torch.Tensor) else type(A).__name__
            raise PeriscopeError(f"A: expected shape (M, N), (B, M, N) or (B, C, M, N), got {got}")
        wall_shape, scene_shape = tuple(wall_shape), tuple(scene_shape)
        M, N = math.prod(wall_shape), math.prod(scene_shape)
        if A.shape[-2:] != (M, N):
            raise PeriscopeError(
                f"A: expected (..., M, N) = (..., {M}, {N}) for wall {wall_shape} and scene {scene_shape}, "
                f"got {tuple(A.shape)}"
            )
        check_finite(A.detach(), "A")
        batch = {2: (), 3: (A.shape[0], 1), 4: tuple(A.shape[:2])}[A.ndim]
        super().__init__(scene_shape, wall_shape, batch, A.dtype, A.device)
        self.A = A

    def apply(self, x: torch.Tensor) -> torch.Tensor:
        self._check_in(x)
        xf = x.reshape(*x.shape[: x.ndim - len(self.in_shape)], -1)
        out = (self.A @ xf.unsqueeze(-1)).squeeze(-1) if self.A.ndim == 4 else xf @ self.A.mT
        return out.reshape(*out.shape[:-1], *self.out_shape)

    def adjoint(self, y: torch.Tensor) -> torch.Tensor:
        self._check_out(y)
        yf = y.reshape(*y.shape[: y.ndim - len(self.out_shape)], -1)
        out = (yf.unsqueeze(-2) @ self.A).squeeze(-2) if self.A.ndim == 4 else yf @ self.A
        return out.reshape(*out.shape[:-1], *self.in_shape)

    def _adjoint_tail(self, y: torch.Tensor, start: int) -> torch.Tensor:
        yf = y.reshape(*y.shape[: y.ndim - len(self.out_shape)], -1)
        At = self.A[..., start:]
        return (yf.unsqueeze(-2) @ At).squeeze(-2) if self.A.ndim == 4 else yf @ At

    def _apply_basis(self, start: int, stop: int, nb: int) -> torch.Tensor:
        cols = self.A[..., start:stop].movedim(-1, 0)  # the columns themselves: (k, *A_batch, M)
        batch = self.batch_shape if self.batch_shape else (1,) * nb
        return cols.reshape(stop - start, *batch, *self.out_shape)

    def to(self, dtype=None, device=None) -> Dense:
        return Dense(self.A.to(dtype=dtype, device=device), self.out_shape, self.in_shape)


class MatrixFree(LinearOperator):
    """A linear operator from callables, e.g. a matrix-free render.

    ``forward_fn`` maps (*lead, *in_shape) -> (*lead, *out_shape) and must be linear; ``adjoint_fn``
    maps back. With ``adjoint_fn=None`` the adjoint is the vector-Jacobian product of
    ``forward_fn`` (exact for a linear map, and itself differentiable). The callables take dtype and
    device from their input; :meth:`to` returns the operator unchanged (give ``dtype`` / ``device``
    when the callables work in one dtype or on one device only). ``cost``: multiply-adds per
    image of one application (:meth:`LinearOperator.cost`; default that of a dense matrix).
    """

    def __init__(
        self,
        forward_fn: Callable[[torch.Tensor], torch.Tensor],
        adjoint_fn: Callable[[torch.Tensor], torch.Tensor] | None,
        in_shape: Sequence[int],
        out_shape: Sequence[int],
        *,
        batch_shape: Sequence[int] = (),
        dtype: torch.dtype | None = None,
        device: torch.device | None = None,
        cost: int | None = None,
    ):
        super().__init__(in_shape, out_shape, batch_shape, dtype, device)
        self.forward_fn = forward_fn
        self.adjoint_fn = adjoint_fn
        self._cost = cost

    def cost(self) -> int:
        return self._cost if self._cost is not None else super().cost()

    def apply(self, x: torch.Tensor) -> torch.Tensor:
        self._check_in(x)
        return self.forward_fn(x)

    def adjoint(self, y: torch.Tensor) -> torch.Tensor:
        self._check_out(y)
        if self.adjoint_fn is not None:
            return self.adjoint_fn(y)
        lead = y.shape[: y.ndim - len(self.out_shape)]
        x = torch.zeros(*lead, *self.in_shape, dtype=y.dtype, device=y.device)
        out, vjp = torch.func.vjp(self.forward_fn, x)
        return vjp(y.expand_as(out))[0]


class KroneckerSum(LinearOperator):
    """A sum of Kronecker products: ``A = sum_l Fz[l] (x) Ex[l]``, scenes (.., h, w) -> (.., H, W).

    ``Fz`` is (L, H, h) and ``Ex`` (L, W, w) (shared by every photo), or (B, L, H, h) and
    (B, L, W, w) (one operator per photo, shared by the channels; batch 1 is stored as shared).
    Entry ``A[iz * W + ix, r * w + c] = sum_l Fz[l, iz, r] * Ex[l, ix, c]`` (the flattening of
    :class:`Dense`), so an image is mapped as ``sum_l Fz[l] @ x @ Ex[l]^T`` without forming A:
    ``L * min(h w W + H h W, H h w + H w W)`` multiply-adds instead of ``H W h w``
    (:meth:`cost`). :func:`torchperiscope.transport.transport_operator` builds one for a posed
    occluder; autograd flows through the factors.

    Example:
        >>> gen = torch.Generator().manual_seed(0)
        >>> Fz, Ex = torch.rand(3, 13, 7, generator=gen), torch.rand(3, 11, 5, generator=gen)
        >>> op = KroneckerSum(Fz, Ex)
        >>> A = sum(torch.kron(Fz[l], Ex[l]) for l in range(3))  # (13 * 11, 7 * 5)
        >>> x = torch.rand(2, 3, 7, 5, generator=gen)
        >>> torch.allclose(op.apply(x).flatten(-2), x.flatten(-2) @ A.T, rtol=1e-5)
        True
        >>> op.compress(1e-6).n_terms <= 3
        True
    """

    exact_dtype = True

    def __init__(self, Fz: torch.Tensor, Ex: torch.Tensor):
        for name, F in (("Fz", Fz), ("Ex", Ex)):
            if not isinstance(F, torch.Tensor) or F.ndim not in (3, 4) or F.numel() == 0:
                got = tuple(F.shape) if isinstance(F, torch.Tensor) else type(F).__name__
                raise PeriscopeError(
                    f"{name}: expected shape (L, rows, cols) or (B, L, rows, cols) with no empty "
                    f"dimension, got {got}"
                )
        if Fz.ndim != Ex.ndim or Fz.shape[: Fz.ndim - 2] != Ex.shape[: Ex.ndim - 2]:
            raise PeriscopeError(
                f"Ex: expected the leading dims {tuple(Fz.shape[:-2])} of Fz, got {tuple(Ex.shape)}"
            )
        if Fz.dtype != Ex.dtype or Fz.device != Ex.device:
            raise PeriscopeError(f"Ex: expected Fz's dtype {Fz.dtype} and device {Fz.device}")
        check_finite(Fz.detach(), "Fz")
        check_finite(Ex.detach(), "Ex")
        if Fz.ndim == 4 and Fz.shape[0] == 1:
            Fz, Ex = Fz[0], Ex[0]
        batch = () if Fz.ndim == 3 else (Fz.shape[0], 1)
        super().__init__(
            Fz.shape[-1:] + Ex.shape[-1:], Fz.shape[-2:-1] + Ex.shape[-2:-1], batch, Fz.dtype, Fz.device
        )
        # stored as (*batch, L, rows, cols) so that they broadcast against (..., B, C, L, ., .)
        self.Fz = Fz if Fz.ndim == 3 else Fz[:, None]
        self.Ex = Ex if Ex.ndim == 3 else Ex[:, None]

    @property
    def n_terms(self) -> int:
        """The number L of Kronecker products."""
        return self.Fz.shape[-3]

    def cost(self) -> int:
        (H, W), (h, w) = self.out_shape, self.in_shape
        return self.n_terms * min(h * w * W + H * h * W, H * h * w + H * w * W)

    def _x_first(self) -> bool:
        (H, W), (h, w) = self.out_shape, self.in_shape
        return h * w * W + H * h * W <= H * h * w + H * w * W

    def _terms(self, x: torch.Tensor, A: torch.Tensor, B: torch.Tensor, A_first: bool) -> torch.Tensor:
        """``sum_l A[l] @ x @ B[l]^T`` for x (..., p, q), A (*batch, L, P, p), B (*batch, L, Q, q).

        The second product contracts the terms and one image axis at once (one matmul with an
        inner size of L * p or L * q), in chunks of terms that bound the intermediate's size."""
        L = A.shape[-3]
        lead = _broadcast_shapes(x.shape[:-2], A.shape[:-3])
        per_term = math.prod(lead) * max(A.shape[-2] * x.shape[-1], x.shape[-2] * B.shape[-2])
        step = max(1, min(L, _CHUNK_ELEMENTS // max(per_term, 1)))
        if A.ndim == 3:
            return self._terms_shared(x, A, B, A_first, step)
        out = None
        x = x.unsqueeze(-3)  # (..., 1, p, q) against the factors' (*batch, L, ., .)
        for l0 in range(0, L, step):
            a, b = A[..., l0 : l0 + step, :, :], B[..., l0 : l0 + step, :, :]
            if A_first:  # u_l = A_l x: (..., l, P, q); then [u_1 .. u_l] @ [B_1 .. B_l]^T
                u = (a @ x).movedim(-3, -2).flatten(-2)  # (..., P, l q)
                part = u @ b.movedim(-3, -2).flatten(-2).mT  # (*batch, l q, Q)
            else:  # t_l = x B_l^T: (..., l, p, Q); then [A_1 .. A_l] @ [t_1; ..; t_l]
                t = (x @ b.mT).flatten(-3, -2)  # (..., l p, Q)
                part = a.movedim(-3, -2).flatten(-2) @ t  # (*batch, P, l p) @ (..., l p, Q)
            out = part if out is None else out + part
        return out

    @staticmethod
    def _terms_shared(x: torch.Tensor, A: torch.Tensor, B: torch.Tensor, A_first: bool, step: int):
        """:meth:`_terms` with factors shared by every image: the images are folded into the rows
        of two plain matrix products per chunk of terms (broadcasting the factors against a batch
        of images would copy them once per image: 11x the time of one image for 8 x 3 images)."""
        (L, P, p), Q, q = A.shape, B.shape[-2], x.shape[-1]
        lead = x.shape[:-2]
        xn = x.reshape(-1, p, q)
        n = xn.shape[0]
        out = None
        for l0 in range(0, L, step):
            a, b = A[l0 : l0 + step], B[l0 : l0 + step]
            k = a.shape[0]
            if A_first:  # [A_1; ..; A_k] @ [x_1 .. x_n], then [u_1 .. u_k] @ [B_1^T; ..; B_k^T]
                u = (a.reshape(k * P, p) @ xn.movedim(0, 1).reshape(p, n * q)).reshape(k, P, n, q)
                part = u.permute(2, 1, 0, 3).reshape(n * P, k * q) @ b.mT.reshape(k * q, Q)
                part = part.reshape(n, P, Q)
            else:  # [x_1; ..; x_n] @ [B_1^T .. B_k^T], then per image [A_1 .. A_k] @ [t_1; ..; t_k]
                t = (xn.reshape(n * p, q) @ b.permute(2, 0, 1).reshape(q, k * Q)).reshape(n, p, k, Q)
                tt = t.permute(0, 3, 2, 1).reshape(n * Q, k * p)  # rows (image, Q), cols (term, p)
                part = (tt @ a.permute(0, 2, 1).reshape(k * p, P)).reshape(n, Q, P).mT
            out = part if out is None else out + part
        return out.reshape(*lead, P, Q)

    def apply(self, x: torch.Tensor) -> torch.Tensor:
        self._check_in(x)
        return self._terms(x, self.Fz, self.Ex, not self._x_first())

    def adjoint(self, y: torch.Tensor) -> torch.Tensor:
        self._check_out(y)
        return self._terms(y, self.Fz.mT, self.Ex.mT, self._x_first())  # apply's order, reversed

    def _apply_basis(self, start: int, stop: int, nb: int) -> torch.Tensor:
        w = self.in_shape[1]
        j = torch.arange(start, stop, device=self.Fz.device)
        cols = torch.einsum(
            "...lak,...lxk->k...ax", self.Fz[..., j // w], self.Ex[..., j % w]
        )  # (k, *batch, H, W): the columns themselves
        return cols if self.batch_shape else cols.reshape(stop - start, *(1,) * nb, *self.out_shape)

    def gram_matrix(self, *, chunk: int | None = None) -> torch.Tensor:
        """``A^T A`` (*batch, N, N) from the factors, ``sum_kl (Fz_k^T Fz_l) (x) (Ex_k^T Ex_l)``:
        ``L^2 N^2`` multiply-adds instead of ``N`` products with ``A^T`` (``chunk`` is unused)."""
        return self._gram_after([])

    def _gram_after(self, outer: list[LinearOperator]) -> torch.Tensor | None:
        """Gram of ``[Weighted(c)] @ [Differencing] @ self`` for a uniform weight ``c``: the
        differences of a Kronecker sum are two Kronecker sums (differences of the rows of ``Ex``,
        then of ``Fz``), each Gram by the formula of :meth:`gram_matrix`."""
        scale, ops = 1.0, list(outer)
        if ops and isinstance(ops[0], Weighted):
            w = ops[0].w.detach()
            if len(ops) > 1 and isinstance(ops[1], Differencing):  # entries D leaves at 0 do not count
                w = torch.cat((w[..., 0, :, :-1].flatten(), w[..., 1, :-1, :].flatten()))
            if not bool((w == w.flatten()[0]).all()):
                return None
            scale, ops = w.flatten()[0] ** 2, ops[1:]
        if ops and isinstance(ops[-1], Differencing):
            ops = ops[:-1]
            parts = [(self.Fz, self.Ex.diff(dim=-2)), (self.Fz.diff(dim=-2), self.Ex)]
        else:
            parts = [(self.Fz, self.Ex)]
        if ops:
            return None
        h, w = self.in_shape
        G = 0
        for Fz, Ex in parts:
            P = torch.einsum("...kar,...las->...klrs", Fz, Fz).flatten(-4, -3)  # (*b, L^2, h, h)
            Q = torch.einsum("...kbc,...lbd->...klcd", Ex, Ex).flatten(-4, -3)  # (*b, L^2, w, w)
            G = G + torch.einsum("...krs,...kcd->...rcsd", P, Q).reshape(*P.shape[:-3], h * w, h * w)
        batch = _broadcast_shapes(self.batch_shape, *(op.batch_shape for op in outer))
        G = G * scale
        return G.expand(*batch, h * w, h * w) if batch else G

    def compress(self, rtol: float | None = None) -> KroneckerSum:
        """The same operator with fewer terms: relative Frobenius error ``<= rtol``.

        ``A`` rearranged as the (H h) x (W w) matrix ``sum_l vec(Fz[l]) vec(Ex[l])^T`` has rank
        ``<= L``; its truncated SVD (QR of both factor stacks, SVD of the L x L core, in float64)
        gives the fewest terms for the tolerance (Van Loan & Pitsianis). ``rtol`` defaults to
        ``sqrt(L) * eps`` of the factors' dtype, the rounding level of a sum of L terms (exact to
        working precision). For a card occluder's transport (126^2 wall, 50^2 scene, L = 108) that
        keeps 6 terms in float32 and 17 in float64. The SVD has no useful derivative for the
        dropped terms: compress factors that do not need autograd.
        """
        if rtol is None:
            rtol = math.sqrt(self.n_terms) * torch.finfo(self.dtype).eps
        if not (math.isfinite(float(rtol)) and float(rtol) >= 0):
            raise PeriscopeError(f"rtol: expected a finite number >= 0, got {rtol!r}")
        L = self.n_terms
        F = self.Fz.detach().double().flatten(-2)  # (*batch, L, H h)
        E = self.Ex.detach().double().flatten(-2)
        Qf, Rf = torch.linalg.qr(F.mT)  # (*batch, Hh, L), (*batch, L, L)
        Qe, Re = torch.linalg.qr(E.mT)
        U, S, Vh = torch.linalg.svd(Rf @ Re.mT)
        tail = S.square().flip(-1).cumsum(-1).flip(-1).sqrt()  # tail[k] = ||S[k:]||
        keep = (tail > float(rtol) * tail[..., :1]).sum(-1)
        r = max(1, int(keep.max()))
        if r >= L:
            return self
        sq = S[..., :r].sqrt()
        Fz = (Qf @ (U[..., :r] * sq[..., None, :])).mT.reshape(*F.shape[:-2], r, *self.Fz.shape[-2:])
        Ex = (Qe @ (Vh[..., :r, :].mT * sq[..., None, :])).mT.reshape(*E.shape[:-2], r, *self.Ex.shape[-2:])
        Fz, Ex = Fz.to(self.dtype), Ex.to(self.dtype)
        if self.batch_shape:
            Fz, Ex = Fz[:, 0], Ex[:, 0]
        return KroneckerSum(Fz, Ex)

    def to(self, dtype=None, device=None) -> KroneckerSum:
        Fz, Ex = (F if not self.batch_shape else F[:, 0] for F in (self.Fz, self.Ex))
        return KroneckerSum(Fz.to(dtype=dtype, device=device), Ex.to(dtype=dtype, device=device))

    def __repr__(self) -> str:
        return super().__repr__()[:-1] + f", n_terms={self.n_terms})"


class Differencing(LinearOperator):
    """The differencing matrix D of eq. 11 on an (H, W) grid: (..., H, W) -> (..., 2, H, W).

    Horizontal and vertical neighbour differences (:func:`grad2d`): component 0 towards the next
    column, component 1 towards the next row; the last column of component 0 and the last row of
    component 1 have no neighbour and are zero. ``D`` cancels a slowly varying background;
    ``||D||^2 < 8``. The same operator is the gradient of the scene TV.
    """

    def __init__(self, H: int, W: int):
        super().__init__((H, W), (2, H, W))

    def cost(self) -> int:
        return 2 * self.in_size

    def apply(self, x: torch.Tensor) -> torch.Tensor:
        self._check_in(x)
        return grad2d(x)

    def adjoint(self, y: torch.Tensor) -> torch.Tensor:
        self._check_out(y)
        return -div2d(y)


class Weighted(LinearOperator):
    """Per-entry weights: ``x -> w * x``, self-adjoint.

    ``w`` is (B | 1, C | 1, *shape), non-negative and finite, acting on (B, C, *shape); weight 0
    excludes an entry (invalid or saturated pixel) from a fit instead of fitting it. For the
    differenced data of eq. 11 use :func:`edge_weights` to turn pixel weights into difference
    weights.
    """

    def __init__(self, w: torch.Tensor):
        if not isinstance(w, torch.Tensor) or w.ndim < 3:
            got = tuple(w.shape) if isinstance(w, torch.Tensor) else type(w).__name__
            raise PeriscopeError(f"w: expected shape (B | 1, C | 1, *shape), got {got}")
        check_finite(w.detach(), "w")
        if bool((w < 0).any()):
            raise PeriscopeError(f"w: expected non-negative weights, found {int((w < 0).sum())} negative")
        super().__init__(w.shape[2:], w.shape[2:], w.shape[:2], w.dtype, w.device)
        self.w = w

    def cost(self) -> int:
        return self.in_size

    def apply(self, x: torch.Tensor) -> torch.Tensor:
        self._check_in(x)
        return x * self.w

    def adjoint(self, y: torch.Tensor) -> torch.Tensor:
        self._check_out(y)
        return y * self.w

    def to(self, dtype=None, device=None) -> Weighted:
        return Weighted(self.w.to(dtype=dtype, device=device))


def _gaussian_matrix(n: int, sigma: float, dtype, device) -> torch.Tensor:
    """(n, n) symmetric 1-D Gaussian blur, sd ``sigma`` (samples), truncated at 3 sd, zero padding."""
    t = torch.arange(n, dtype=dtype, device=device)
    d = t[:, None] - t[None]
    r = math.ceil(3 * sigma)
    k = torch.exp(-0.5 * (d / sigma) ** 2) * (d.abs() <= r)
    norm = torch.exp(-0.5 * (torch.arange(-r, r + 1, dtype=dtype, device=device) / sigma) ** 2).sum()
    return k / norm


def gaussian_blur(x: torch.Tensor, sigma: float) -> torch.Tensor:
    """Separable Gaussian blur of images (..., H, W), sd ``sigma`` pixels on both axes (truncated at
    3 sd, the interior kernel summing to 1, zero padding), as ``K_z x K_x``: a symmetric matrix,
    so the blur is its own adjoint. ``sigma = 0``: the identity; the kernel radius ``3 sigma`` may
    be at most 10 times the image's larger side."""
    _check_image(x, "x")
    sigma = check_positive(sigma, "sigma", strict=False)
    H, W = x.shape[-2:]
    if 3 * sigma > 10 * max(H, W):
        raise PeriscopeError(
            f"sigma: expected a kernel radius 3 sigma <= 10 x the image's larger side {max(H, W)}, "
            f"got {sigma!r}"
        )
    if sigma == 0:
        return x
    kz = _gaussian_matrix(H, sigma, x.dtype, x.device)
    kx = _gaussian_matrix(W, sigma, x.dtype, x.device)
    return kz @ x @ kx


def monomials(x: torch.Tensor, z: torch.Tensor, degree: int) -> list[torch.Tensor]:
    """``x^i z^j`` for ``1 <= i + j <= degree``, in the order :func:`polynomial_basis` uses."""
    return [x**i * z**j for i in range(degree + 1) for j in range(degree + 1 - i) if i + j > 0]


def polynomial_basis(
    H: int, W: int, degree: int, constant: bool = True, dtype=torch.float64, device=None
) -> torch.Tensor:
    """Monomials ``x^i z^j`` (``1 <= i + j <= degree``, the constant first when ``constant``) on an
    (H, W) wall grid with ``x, z`` in [-1, 1], (nb, H, W): the smooth-background nuisance basis."""
    z = torch.linspace(-1, 1, H, dtype=dtype, device=device)[:, None].expand(H, W)
    x = torch.linspace(-1, 1, W, dtype=dtype, device=device)[None, :].expand(H, W)
    cols = monomials(x, z, degree)
    if constant:
        cols.insert(0, torch.ones(H, W, dtype=dtype, device=device))
    return torch.stack(cols) if cols else torch.zeros(0, H, W, dtype=dtype, device=device)


class Complement(LinearOperator):
    """Projector onto the orthogonal complement of a span: ``x -> x - Q Q^T x``, self-adjoint,
    idempotent, ``||P||^2 = 1``.

    ``basis`` is (*batch, k, *shape) with batch ``()`` or ``(B | 1, C | 1)``: k vectors per item,
    orthonormalized (``Q``, QR in float64; directions with ``|R_ii| <= 1e-10 max |R_ii|`` are
    dropped, so a dependent basis is fine). Composed after the data transform, it makes the span a
    free nuisance that a fit cannot use: ``min_c ||r - B c||^2 = ||P r||^2``.
    """

    exact_dtype = True

    def __init__(self, basis: torch.Tensor, shape: Sequence[int]):
        shape = tuple(int(s) for s in shape)
        if not isinstance(basis, torch.Tensor) or basis.ndim not in (len(shape) + 1, len(shape) + 3) or tuple(
            basis.shape[basis.ndim - len(shape) :]
        ) != shape or basis.numel() == 0:
            got = tuple(basis.shape) if isinstance(basis, torch.Tensor) else type(basis).__name__
            want = ", ".join(map(str, shape))
            raise PeriscopeError(
                f"basis: expected shape (*batch, k, {want}) with no empty dimension, got {got}"
            )
        check_finite(basis.detach(), "basis")
        batch = basis.shape[: basis.ndim - len(shape) - 1]
        V = basis.reshape(*batch, basis.shape[len(batch)], -1).mT.double()  # (*batch, n, k)
        Q, R = torch.linalg.qr(V)
        d = R.diagonal(dim1=-2, dim2=-1).abs()
        keep = d > 1e-10 * d.amax(-1, keepdim=True).clamp_min(1e-300)
        super().__init__(shape, shape, batch, basis.dtype, basis.device)
        self.Q = (Q * keep[..., None, :]).to(basis.dtype)

    @classmethod
    def _from_q(cls, Q: torch.Tensor, shape) -> Complement:
        op = cls.__new__(cls)
        LinearOperator.__init__(op, shape, shape, Q.shape[:-2], Q.dtype, Q.device)
        op.Q = Q
        return op

    def cost(self) -> int:
        return 2 * self.in_size * self.Q.shape[-1]

    def apply(self, x: torch.Tensor) -> torch.Tensor:
        self._check_in(x)
        xf = x.flatten(x.ndim - len(self.in_shape)).unsqueeze(-2)  # (*lead, 1, n)
        out = xf - (xf @ self.Q) @ self.Q.mT  # leading dims broadcast against the batch
        return out.reshape(*out.shape[:-2], *self.in_shape)

    adjoint = apply

    def gram_of(self, inner: LinearOperator) -> torch.Tensor:
        """The explicit Gram of ``self @ inner``: ``G_inner - V^T V`` with ``V = Q^T inner``
        (``k`` adjoint products), keeping ``inner``'s structured Gram formula."""
        k = self.Q.shape[-1]
        cols = self.Q.movedim(-1, 0).reshape(k, *self.batch_shape, *self.in_shape)
        V = inner.adjoint(cols)  # (k, *batch', *inner.in_shape)
        V = V.reshape(k, *V.shape[1 : V.ndim - len(inner.in_shape)], -1).movedim(0, -2)  # (*b, k, N)
        return inner.gram_matrix() - V.mT @ V

    def to(self, dtype=None, device=None) -> Complement:
        return Complement._from_q(self.Q.to(dtype=dtype, device=device), self.in_shape)


class Composition(LinearOperator):
    """``outer @ inner``: ``x -> outer(inner(x))``; ``inner.out_shape`` must equal ``outer.in_shape``."""

    def __init__(self, outer: LinearOperator, inner: LinearOperator):
        for name, op in (("outer", outer), ("inner", inner)):
            if not isinstance(op, LinearOperator):
                raise PeriscopeError(f"{name}: expected a LinearOperator, got {type(op).__name__}")
        if inner.out_shape != outer.in_shape:
            raise PeriscopeError(
                f"inner: expected out_shape {outer.in_shape} to match the outer operator's in_shape, "
                f"got {inner.out_shape}"
            )
        batch = _broadcast_shapes(outer.batch_shape, inner.batch_shape)
        dtype = outer.dtype if outer.dtype is not None else inner.dtype
        device = outer.device if outer.device is not None else inner.device
        super().__init__(inner.in_shape, outer.out_shape, batch, dtype, device)
        self.outer, self.inner = outer, inner

    def cost(self) -> int:
        return self.outer.cost() + self.inner.cost()

    def apply(self, x: torch.Tensor) -> torch.Tensor:
        return self.outer.apply(self.inner.apply(x))

    def adjoint(self, y: torch.Tensor) -> torch.Tensor:
        return self.inner.adjoint(self.outer.adjoint(y))

    def _apply_basis(self, start: int, stop: int, nb: int) -> torch.Tensor:
        return self.outer.apply(self.inner._apply_basis(start, stop, nb))

    def _factors(self) -> list[LinearOperator]:
        """The chain of non-composite factors, outermost first."""
        out = []
        for op in (self.outer, self.inner):
            out += op._factors() if isinstance(op, Composition) else [op]
        return out

    def gram_matrix(self, *, chunk: int | None = None) -> torch.Tensor:
        ops = self._factors()
        if isinstance(ops[0], Complement):  # a low-rank correction of the inner Gram
            return ops[0].gram_of(compose(*ops[1:]))
        G = ops[-1]._gram_after(ops[:-1])  # e.g. differences of a Kronecker sum: a formula
        return G if G is not None else super().gram_matrix(chunk=chunk)

    def _adjoint_tail(self, y: torch.Tensor, start: int) -> torch.Tensor:
        return self.inner._adjoint_tail(self.outer.adjoint(y), start)

    def to(self, dtype=None, device=None) -> Composition:
        return Composition(self.outer.to(dtype, device), self.inner.to(dtype, device))

    def __repr__(self) -> str:
        return f"{self.outer!r} @ {self.inner!r}"


def compose(*ops: LinearOperator) -> LinearOperator:
    """``compose(A, B, C) = A @ B @ C`` (``C`` applied first)."""
    if not ops:
        raise PeriscopeError("ops: expected at least one LinearOperator, got none")
    out = ops[-1]
    for op in reversed(ops[:-1]):
        out = Composition(op, out)
    return out
