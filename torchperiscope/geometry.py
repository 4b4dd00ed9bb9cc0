"""Geometry of the periscopy setup: hidden scene plane, wall, sampling and source quadrature.

World coordinates in metres: x right, y depth (hidden scene plane at y = 0, wall at y = D), z up.

* Wall pixels (the photograph): ``H x W``, row 0 at the top (largest z), column 0 at the smallest
  x; flattened row-major, ``m = iz * W + ix``. Pixel samples sit at the pixel centres.
* Scene patches (the recovered image): ``h x w``, as the hidden plane is seen from the wall: row 0
  at the largest z, column 0 at the largest x; flattened row-major, ``n = r * w + c``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import torch

from ._checks import PeriscopeError, check_int, check_positive, check_range, check_shape

__all__ = ["ScenePlane", "Wall", "Geometry", "Quadrature", "grid_quadrature", "area_matrix", "area_resample"]


def _resolution(res, name: str) -> tuple[int, int]:
    try:
        r = tuple(int(v) for v in res)
    except (TypeError, ValueError):
        raise PeriscopeError(f"{name}: expected [rows, columns] of positive integers, got {res!r}") from None
    if len(r) != 2 or min(r) < 1 or any(float(a) != float(b) for a, b in zip(r, res, strict=False)):
        raise PeriscopeError(f"{name}: expected [rows, columns] of positive integers, got {res!r}")
    return r


def _number(value, name: str) -> float:
    try:
        return float(value)
    except (TypeError, ValueError):
        raise PeriscopeError(f"{name}: expected a number, got {value!r}") from None


@dataclass(frozen=True)
class ScenePlane:
    """The hidden rectangle ``x in [x0, x1], z in [z0, z1]`` of the plane y = 0, in ``h x w`` patches."""

    x: tuple[float, float]
    z: tuple[float, float]
    resolution: tuple[int, int]

    def __post_init__(self):
        object.__setattr__(self, "x", check_range(self.x, "scene.x"))
        object.__setattr__(self, "z", check_range(self.z, "scene.z"))
        object.__setattr__(self, "resolution", _resolution(self.resolution, "scene.resolution"))

    @property
    def patch_size(self) -> tuple[float, float]:
        """(height, width) of one patch in metres."""
        h, w = self.resolution
        return (self.z[1] - self.z[0]) / h, (self.x[1] - self.x[0]) / w

    def centres(self, dtype=torch.float64, device=None) -> tuple[torch.Tensor, torch.Tensor]:
        """Patch centres: ``xs`` (w,) descending (column 0 = largest x), ``zs`` (h,) descending."""
        h, w = self.resolution
        dz, dx = self.patch_size
        xs = self.x[1] - (torch.arange(w, dtype=dtype, device=device) + 0.5) * dx
        zs = self.z[1] - (torch.arange(h, dtype=dtype, device=device) + 0.5) * dz
        return xs, zs


@dataclass(frozen=True)
class Wall:
    """The camera's field of view on the wall plane y = ``depth``: ``x in [x0, x1], z in [z0, z1]``,
    sampled at ``H x W`` pixel centres."""

    depth: float
    x: tuple[float, float]
    z: tuple[float, float]
    resolution: tuple[int, int] = (126, 126)

    def __post_init__(self):
        object.__setattr__(self, "depth", check_positive(_number(self.depth, "wall.depth"), "wall.depth"))
        object.__setattr__(self, "x", check_range(self.x, "wall.x"))
        object.__setattr__(self, "z", check_range(self.z, "wall.z"))
        object.__setattr__(self, "resolution", _resolution(self.resolution, "wall.resolution"))

    @property
    def pixel_size(self) -> tuple[float, float]:
        """(height, width) of one wall pixel in metres."""
        H, W = self.resolution
        return (self.z[1] - self.z[0]) / H, (self.x[1] - self.x[0]) / W

    def grid(self, dtype=torch.float64, device=None) -> tuple[torch.Tensor, torch.Tensor]:
        """Pixel centres: ``xs`` (W,) ascending, ``zs`` (H,) descending (row 0 = top)."""
        H, W = self.resolution
        dz, dx = self.pixel_size
        xs = self.x[0] + (torch.arange(W, dtype=dtype, device=device) + 0.5) * dx
        zs = self.z[1] - (torch.arange(H, dtype=dtype, device=device) + 0.5) * dz
        return xs, zs


@dataclass(frozen=True)
class Geometry:
    """A hidden scene plane and a wall in front of it (``wall.depth`` = D > 0)."""

    scene: ScenePlane
    wall: Wall

    @property
    def depth(self) -> float:
        return self.wall.depth

    @property
    def M(self) -> int:
        """Number of wall pixels."""
        return math.prod(self.wall.resolution)

    @property
    def N(self) -> int:
        """Number of scene patches."""
        return math.prod(self.scene.resolution)

    def with_resolution(self, scene=None, wall=None) -> Geometry:
        """A copy with another scene (h, w) and/or wall (H, W) resolution."""
        s = self.scene if scene is None else replace(self.scene, resolution=scene)
        w = self.wall if wall is None else replace(self.wall, resolution=wall)
        return Geometry(s, w)

    @classmethod
    def from_config(cls, scene: dict, wall: dict) -> Geometry:
        return cls(ScenePlane(**scene), Wall(**wall))


@dataclass(frozen=True)
class Quadrature:
    """Point sources that make up each scene patch: ``points`` (N, S, 3) on y = 0, ``weights`` (N, S).

    A transport entry is ``sum_s weights[n, s] * kernel(points[n, s], p)``. When the sources of each
    patch form a tensor grid (``grid_shape = (qz, qx)``, sources ordered z-major), the transport
    uses a separable fast path.
    """

    points: torch.Tensor
    weights: torch.Tensor
    grid_shape: tuple[int, int] | None = None

    def __post_init__(self):
        b = check_shape(self.points, ["N", "S", 3], "quadrature.points")
        check_shape(self.weights, [b["N"], b["S"]], "quadrature.weights")
        if not bool(torch.isfinite(self.points).all()) or not bool(torch.isfinite(self.weights).all()):
            raise PeriscopeError("quadrature: points and weights must be finite")
        if bool((self.points[..., 1] != 0).any()):
            raise PeriscopeError("quadrature.points: sources must lie in the scene plane y = 0")
        if bool((self.weights < 0).any()):
            raise PeriscopeError("quadrature.weights: expected non-negative weights")
        if self.grid_shape is not None and math.prod(self.grid_shape) != b["S"]:
            raise PeriscopeError(
                f"quadrature.grid_shape: {self.grid_shape} does not hold S = {b['S']} sources"
            )

    @property
    def n_sources(self) -> int:
        return self.points.shape[0] * self.points.shape[1]

    def to(self, dtype=None, device=None) -> Quadrature:
        return Quadrature(
            self.points.to(dtype=dtype, device=device),
            self.weights.to(dtype=dtype, device=device),
            self.grid_shape,
        )

    @classmethod
    def from_points(cls, points: torch.Tensor, weights: torch.Tensor | None = None) -> Quadrature:
        """Explicit sources (N, S, 3); ``weights`` default to 1 per source (the published code's
        convention: a patch's entry is the plain sum over its sources)."""
        points = torch.as_tensor(points)
        if weights is None:
            weights = torch.ones(points.shape[:2], dtype=points.dtype, device=points.device)
        return cls(points, torch.as_tensor(weights, dtype=points.dtype, device=points.device))


def grid_quadrature(
    scene: ScenePlane, q: int | tuple[int, int], dtype=torch.float64, device=None
) -> Quadrature:
    """Midpoint rule: ``qz x qx`` sources at the centres of equal sub-cells of every patch.

    Weights are ``patch area / (qz qx)`` (m^2), so a transport column approximates the integral of
    eq. 6 over the patch and a recovered scene is in radiance units whatever the resolution.
    """
    try:
        qz, qx = (q, q) if isinstance(q, int) else tuple(q)
        ok = int(qz) == qz and int(qx) == qx and qz >= 1 and qx >= 1
    except (TypeError, ValueError, OverflowError):
        ok = False
    if not ok:
        raise PeriscopeError(f"quadrature: expected a positive integer (or pair), got {q!r}")
    qz, qx = int(qz), int(qx)
    h, w = scene.resolution
    dz, dx = scene.patch_size
    xs, zs = scene.centres(dtype, device)
    ox = (torch.arange(qx, dtype=dtype, device=device) + 0.5) / qx * dx - dx / 2
    oz = (torch.arange(qz, dtype=dtype, device=device) + 0.5) / qz * dz - dz / 2
    # sources of patch (r, c): x = xs[c] - ox[i], z = zs[r] - oz[j] (descending, like the patches)
    px = xs[:, None] - ox[None, :]  # (w, qx)
    pz = zs[:, None] - oz[None, :]  # (h, qz)
    X = px[None, :, None, :].expand(h, w, qz, qx)
    Z = pz[:, None, :, None].expand(h, w, qz, qx)
    pts = torch.stack([X, torch.zeros_like(X), Z], dim=-1).reshape(h * w, qz * qx, 3)
    wts = torch.full((h * w, qz * qx), dz * dx / (qz * qx), dtype=dtype, device=device)
    return Quadrature(pts, wts, (qz, qx))


def area_matrix(n_out: int, n_in: int, dtype=torch.float64, device=None) -> torch.Tensor:
    """(n_out, n_in) exact area-averaging weights between two uniform grids of the same extent:
    the fraction of output cell i covered by input cell j (rows sum to 1)."""
    n_out, n_in = check_int(n_out, "n_out"), check_int(n_in, "n_in")
    a = torch.arange(n_out + 1, dtype=torch.float64) / n_out
    b = torch.arange(n_in + 1, dtype=torch.float64) / n_in
    lo = torch.maximum(a[:-1, None], b[None, :-1])
    hi = torch.minimum(a[1:, None], b[None, 1:])
    return ((hi - lo).clamp_min(0) * n_out).to(dtype=dtype, device=device)


def area_resample(image: torch.Tensor, resolution: tuple[int, int]) -> torch.Tensor:
    """Exact area averaging of images (..., H0, W0) onto an (h, w) grid of the same extent (any
    ratio, up or down): each output pixel is the mean of the input over its area."""
    if not isinstance(image, torch.Tensor) or image.ndim < 2:
        raise PeriscopeError(
            f"image: expected a tensor (..., H, W), got {getattr(image, 'shape', type(image))}"
        )
    h, w = _resolution(resolution, "resolution")
    Rz = area_matrix(h, image.shape[-2], image.dtype, image.device)
    Rx = area_matrix(w, image.shape[-1], image.dtype, image.device)
    return Rz @ image @ Rx.T
