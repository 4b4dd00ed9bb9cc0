"""Synthetic photographs: ``photo = bin(A_fine f) + b + noise`` with explicit randomness.

To avoid the inverse crime, :func:`simulate_photo` renders on a finer model than an inversion
uses: a fine ground-truth grid, many sources per ground-truth pixel, a fine wall grid that is then
area-binned to the working resolution (pixel integration instead of centre sampling), an optional
emitter profile, a smooth ambient term at a target signal-to-background ratio (SBR), optional lens
vignetting, and Gaussian or Poisson-Gaussian noise at a target SNR.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch

from ._checks import (
    PeriscopeError,
    check_dtype,
    check_finite,
    check_int,
    check_positive,
    check_range,
    check_shape,
)
from .geometry import Geometry, _resolution, area_resample
from .occluders import Occluder, check_pose
from .transport import render

__all__ = [
    "bin_photo",
    "ambient_field",
    "add_noise",
    "vignetting",
    "simulate_photo",
    "SimulatedPhoto",
    "builtin_scene",
    "BUILTIN_SCENES",
]


def bin_photo(photo: torch.Tensor, resolution: tuple[int, int]) -> torch.Tensor:
    """Area-bin photos (B, C, H0, W0) to (B, C, H, W): mean pooling for integer factors."""
    check_shape(photo, ["B", "C", "H0", "W0"], "photo")
    H0, W0 = photo.shape[-2:]
    H, W = _resolution(resolution, "resolution")
    if H0 % H == 0 and W0 % W == 0:
        return torch.nn.functional.avg_pool2d(photo, (H0 // H, W0 // W))
    return area_resample(photo, (H, W))


def ambient_field(
    shape,
    generator: torch.Generator | None = None,
    dtype=torch.float64,
    variation: float = 0.3,
    lamps: int = 3,
    shadows: tuple | None = None,
    distance: tuple[float, float] = (0.3, 1.5),
    height: tuple[float, float] = (-1.0, 2.0),
    device=None,
):
    """A smooth positive ambient field of mean 1, shape (B, C, H, W): the irradiance that ``lamps``
    isotropic point lamps outside the hidden scene (random positions ``distance`` (default 0.3-1.5)
    wall widths in front of the wall, ``height`` (default -1 to 2) wall widths above the field of
    view's lower edge, up to one wall width beyond its sides; random colours) cast on the
    Lambertian wall, ``d / r^3`` per lamp, rescaled to relative peak-to-peak ``variation``.
    Physically shaped, so it is *not* in the low-order polynomial background that the localization
    projects out.

    ``shadows``: optional ``(geometry, occluder, pose)`` (pose (B | 1, 3 | 6)). The lamps are then
    placed in that world (the field's wall units mapped onto ``geometry.wall``'s pixel centres) and
    the occluder shadows each lamp that is farther from the wall than it (hard shadows integrated
    over each wall pixel; of a 3D mesh, only the faces wholly nearer the wall than the lamp); the
    same random draws, so the lamps are where they are without it. ``device``: where the field is
    made (the generator's device, as :func:`add_noise`'s)."""
    B, C, H, W = shape
    near, far = check_range(distance, "distance")
    if not near > 0:
        raise PeriscopeError(
            f"distance: expected lamps in front of the wall (> 0 wall widths), got {distance!r}"
        )
    low, high = check_range(height, "height")
    kw = dict(dtype=dtype, device=device)
    z = torch.linspace(1, 0, H, **kw)[:, None]  # wall coordinates in wall widths, row 0 on top
    x = torch.linspace(0, 1, W, **kw)[None, :]
    u = torch.rand(B, lamps, 3, generator=generator, **kw)
    lx, lz, ld = 3 * u[..., 0] - 1, low + (high - low) * u[..., 1], near + (far - near) * u[..., 2]
    r2 = (x - lx[..., None, None]) ** 2 + (z - lz[..., None, None]) ** 2 + ld[..., None, None] ** 2
    E = ld[..., None, None] / r2**1.5  # (B, lamps, H, W)
    if shadows is not None:
        E = E * _lamp_visibility(shadows, lx, lz, ld, (H, W))
    colour = 0.5 + torch.rand(B, C, lamps, generator=generator, **kw)
    field_ = torch.einsum("bcl,blhw->bchw", colour, E / E.mean((-2, -1), keepdim=True))
    span = (field_.amax((-2, -1), keepdim=True) - field_.amin((-2, -1), keepdim=True)).clamp_min(1e-12)
    field_ = 1 + variation * (field_ - field_.mean((-2, -1), keepdim=True)) / span
    return field_ / field_.mean((-2, -1), keepdim=True)


def _lamp_visibility(shadows, lx, lz, ld, shape) -> torch.Tensor:
    """(B, lamps, H, W) visibility of lamps at wall-unit positions through the posed occluder."""
    from .geometry import Geometry
    from .visibility import visibility

    geometry, occluder, pose = shadows
    if (
        not isinstance(geometry, Geometry)
        or tuple(geometry.wall.resolution) != tuple(shape)
        or not isinstance(occluder, Occluder)
    ):
        raise PeriscopeError(
            f"shadows: expected (Geometry with a {shape[0]} x {shape[1]} wall, Occluder, pose)"
        )
    wall = geometry.wall
    xs, zs = wall.grid(lx.dtype, lx.device)  # pixel centres: x ascending, z descending
    span = (xs[-1] - xs[0], zs[0] - zs[-1])
    lamp = torch.stack([xs[0] + lx * span[0], wall.depth - ld * span[0], zs[-1] + lz * span[1]], -1)
    pose = check_pose(pose).to(lx.dtype)
    V = occluder.vertices(pose)  # (B | 1, F, K, 3)
    B, L = lx.shape
    out = torch.ones(B, L, *shape, dtype=lx.dtype, device=lx.device)
    for b in range(B):
        ib = b if V.shape[0] > 1 else 0
        Vb = V[ib]
        for i in range(L):
            faces = (Vb[..., 1] > lamp[b, i, 1]).all(-1)  # wholly nearer the wall than the lamp
            if bool(faces.any()):
                facing = occluder.facing(pose[ib : ib + 1], Vb[None], lamp[b, i][None])  # a closed mesh's
                vis = visibility(
                    Vb[faces][None],
                    lamp[b, i][None],
                    xs,
                    zs,
                    wall.depth,
                    wall.pixel_size,
                    mode="soft",
                    width=0.05,
                    groups=None if occluder.groups is None else occluder.groups[faces],
                    facing=None if facing is None else facing[..., faces],
                    pairs=tuple(
                        q for q, keep in zip(occluder.edge_pairs(), faces.tolist(), strict=True) if keep
                    ),
                    sides=tuple(n for n, keep in zip(occluder.sides(), faces.tolist(), strict=True) if keep),
                )
                out[b, i] = vis[0, 0]
    return out


def add_noise(
    photo: torch.Tensor,
    snr_db: float | None,
    generator: torch.Generator | None = None,
    poisson_peak: float | None = None,
    reference: torch.Tensor | None = None,
) -> tuple[torch.Tensor, float]:
    """Noisy photos and the Gaussian sigma used.

    The camera is fixed by ``reference`` (default ``photo``): Gaussian noise with
    SNR (dB) = 10 log10(mean(reference^2) / sigma^2), and with ``poisson_peak`` shot noise first,
    Poisson on photon counts with ``poisson_peak`` photons at the brightest pixel of ``reference``
    (then rescaled back). Light in ``photo`` beyond ``reference`` (ambient light at a fixed
    exposure) thus adds shot noise but does not change the read noise.
    """
    ref = photo if reference is None else reference
    out = photo
    if poisson_peak is not None:
        peak = check_positive(poisson_peak, "poisson_peak")
        scale = peak / ref.amax().clamp_min(1e-300)
        out = torch.poisson((photo * scale).clamp_min(0), generator=generator) / scale
    sigma = 0.0
    if snr_db is not None:
        snr = float(snr_db)
        if not math.isfinite(snr):
            raise PeriscopeError(f"snr_db: expected a finite number (dB) or None, got {snr_db!r}")
        power = (ref * ref).mean()
        sigma = float(torch.sqrt(power / 10 ** (snr / 10)))
        out = out + sigma * torch.randn(
            photo.shape, generator=generator, dtype=photo.dtype, device=photo.device
        )
    return out, sigma


@dataclass
class SimulatedPhoto:
    """A simulated photograph (B, C, H, W) with its parts and settings."""

    photo: torch.Tensor
    clean: torch.Tensor  # binned A f, no ambient, no noise
    ambient: torch.Tensor  # the ambient term added (zeros without)
    sigma: float
    meta: dict = field(default_factory=dict)
    ambient_frame: torch.Tensor | None = None  # the ambient light alone, its own noise (ambient_frame=True)
    flat_frame: torch.Tensor | None = None  # the camera's flat field, its own noise (flat_frame=True)


FLAT_EXPOSURES = 16  # a simulated flat-field frame averages this many exposures


def vignetting(geometry: Geometry, distance: float, dtype=torch.float64, device=None) -> torch.Tensor:
    """Natural (cos^4) vignetting (H, W) of a camera at ``distance`` metres from the centre of the
    field of view on the wall, its axis along the wall's normal, on ``geometry.wall``'s pixels:
    ``cos^4`` of the angle between the axis and each wall pixel, 1 on the axis. At 1.5 m the
    corners of the 0.437 m D11 field of view get 0.92, at 0.8 m 0.76; real lenses add optical
    vignetting to this, so it is the least a photo has."""
    d = check_positive(distance, "vignetting")
    w = geometry.wall
    x, z = w.grid(dtype, device)
    r2 = (x[None] - sum(w.x) / 2) ** 2 + (z[:, None] - sum(w.z) / 2) ** 2
    return (d * d / (d * d + r2)) ** 2


def simulate_photo(
    scene: torch.Tensor,
    geometry: Geometry,
    occluder,
    pose: torch.Tensor,
    *,
    photo_resolution: tuple[int, int] | None = None,
    quadrature: int = 8,
    emitter=(0.0, 0.0),
    snr_db: float | None = 45.0,
    sbr: float | None = None,
    poisson_peak: float | None = None,
    generator: torch.Generator | None = None,
    ambient_frame: bool = False,
    frame_drift: float = 0.0,
    frame_exposures: int = 1,
    lamp_shadows: bool = True,
    lamp_distance: tuple[float, float] = (0.3, 1.5),
    lamp_height: tuple[float, float] = (-1.0, 2.0),
    vignetting_distance: float | None = None,
    flat_frame: bool = False,
    dtype=torch.float64,
) -> SimulatedPhoto:
    """Render ground-truth scenes (B, C, hg, wg) (radiance on ``geometry.scene``'s rectangle, the
    scene convention: row 0 = largest z, column 0 = largest x) to photos at ``geometry.wall``'s
    resolution.

    The render uses ``quadrature`` x ``quadrature`` sources per ground-truth pixel and a wall grid of
    ``photo_resolution`` (default: the working resolution) that is area-binned to
    ``geometry.wall.resolution``; then ambient light ``b`` with mean(signal) / mean(b) = ``sbr`` and
    noise are added. The noise is set by the signal (``snr_db`` and ``poisson_peak`` of the photo
    without ambient light, :func:`add_noise`): one camera at one exposure, so switching the ambient
    light on adds its shot noise (with ``poisson_peak``) but leaves the read noise as it was.

    ``ambient_frame``: also take the *ambient frame* -- the same camera and exposure with the hidden
    scene dark, i.e. the ambient light alone with noise of its own (drawn after the photo's, so the
    photo is the same either way) -- in ``SimulatedPhoto.ambient_frame``; ``frame_drift``: its lamps
    that fraction dimmer than the photo's (lights that drifted between the exposures; the photo's
    ambient light is then ``1 / (1 - frame_drift)`` times the frame's); ``frame_exposures``: the
    frame is the mean of that many exposures (its noise variance 1 / n of one exposure's).

    ``lamp_shadows``: the occluder also shadows the ambient lamps that are farther from the wall
    than it (:func:`ambient_field`'s ``shadows``; False, or no occluder: every lamp lights the
    whole wall). ``lamp_distance`` / ``lamp_height``: the lamps' ranges of distance from the wall and
    of height above the field of view's lower edge, in wall widths.

    ``vignetting_distance``: the camera's natural vignetting (:func:`vignetting`) multiplies all the
    light it records (scene and ambient; ``clean`` and ``ambient`` include it). ``flat_frame``: also
    take the camera's flat field (that vignetting on a uniform target of mean 1, the mean of
    ``FLAT_EXPOSURES`` exposures with noise at ``snr_db`` each) in ``SimulatedPhoto.flat_frame``,
    as :func:`torchperiscope.camera.flat_field` takes.
    """
    check_shape(scene, ["B", "C", "h", "w"], "scene")
    check_finite(scene, "scene")
    check_dtype(dtype, "dtype")
    if bool((scene < 0).any()):
        raise PeriscopeError("scene: radiance must be non-negative")
    fine = geometry.with_resolution(scene=scene.shape[-2:], wall=photo_resolution or geometry.wall.resolution)
    Hf, Wf = fine.wall.resolution
    H, W = geometry.wall.resolution
    if Hf < H or Wf < W:
        raise PeriscopeError(
            f"photo_resolution: expected at least the working resolution {(H, W)}, got {(Hf, Wf)}"
        )
    raw = render(scene.to(dtype), fine, occluder, pose, quadrature=quadrature, emitter=emitter, dtype=dtype)
    clean = bin_photo(raw, (H, W))
    amb = torch.zeros_like(clean)
    if sbr is not None:
        check_positive(sbr, "sbr")
        level = clean.mean((-2, -1), keepdim=True).mean(1, keepdim=True) / float(sbr)
        shadows = (geometry, occluder, pose) if lamp_shadows and occluder is not None else None
        amb = level * ambient_field(
            clean.shape,
            generator,
            dtype,
            shadows=shadows,
            distance=lamp_distance,
            height=lamp_height,
            device=clean.device,
        )
    vig = torch.ones((), dtype=dtype)
    if vignetting_distance is not None:
        vig = vignetting(geometry, vignetting_distance, dtype, clean.device)
        clean, amb = clean * vig, amb * vig
    photo, sigma = add_noise(clean + amb, snr_db, generator, poisson_peak, reference=clean)
    frame = None
    if ambient_frame:
        drift = float(frame_drift)
        if not (math.isfinite(drift) and -1 < drift < 1):
            raise PeriscopeError(f"frame_drift: expected a fraction in (-1, 1), got {frame_drift!r}")
        n = check_int(frame_exposures, "frame_exposures")
        snr_n = None if snr_db is None else float(snr_db) + 10 * math.log10(n)
        peak_n = None if poisson_peak is None else n * check_positive(poisson_peak, "poisson_peak")
        frame = add_noise((1 - drift) * amb, snr_n, generator, peak_n, reference=clean)[0]
    flat = None
    if flat_frame:  # the mean of FLAT_EXPOSURES exposures at snr_db each
        flat_snr = None if snr_db is None else float(snr_db) + 10 * math.log10(FLAT_EXPOSURES)
        flat = add_noise(vig.expand_as(clean).clone(), flat_snr, generator)[0]
    meta = dict(
        photo_resolution=(Hf, Wf),
        quadrature=quadrature,
        emitter=tuple(emitter),
        snr_db=snr_db,
        sbr=sbr,
        poisson_peak=poisson_peak,
        sigma=sigma,
        scene_resolution=tuple(scene.shape[-2:]),
        ambient_frame=ambient_frame,
        frame_drift=frame_drift,
        frame_exposures=frame_exposures,
        lamp_shadows=lamp_shadows,
        lamp_distance=tuple(lamp_distance),
        lamp_height=tuple(lamp_height),
        vignetting_distance=vignetting_distance,
        flat_frame=flat_frame,
    )
    return SimulatedPhoto(photo, clean, amb, sigma, meta, frame, flat)


def _disk(zz, xx, cz, cx, r):
    return ((zz - cz) ** 2 + (xx - cx) ** 2 <= r * r).double()


def _shapes(h: int, w: int) -> torch.Tensor:
    """Coloured shapes on a dark background, like the published card scenes."""
    zz, xx = torch.meshgrid(
        torch.linspace(0, 1, h, dtype=torch.float64),
        torch.linspace(0, 1, w, dtype=torch.float64),
        indexing="ij",
    )
    img = torch.full((3, h, w), 0.05, dtype=torch.float64)
    colours = [
        ((1.0, 0.15, 0.1), _disk(zz, xx, 0.3, 0.28, 0.17)),
        ((0.1, 0.9, 0.2), ((zz - 0.68).abs() < 0.16).double() * ((xx - 0.3).abs() < 0.16).double()),
        (
            (0.15, 0.3, 1.0),
            ((zz > 0.52) & (zz < 0.9) & (xx > 0.55) & (xx < 0.9) & ((xx - 0.55) > (0.9 - zz) * 0.9)).double(),
        ),
        ((1.0, 0.9, 0.2), _disk(zz, xx, 0.25, 0.75, 0.12)),
        ((0.9, 0.9, 0.9), ((zz - 0.47).abs() < 0.03).double() * ((xx - 0.5).abs() < 0.45).double()),
    ]
    for rgb, mask in colours:
        img = img * (1 - mask) + torch.tensor(rgb, dtype=torch.float64)[:, None, None] * mask
    return img


def _gradient_rings(h: int, w: int) -> torch.Tensor:
    """Smooth colour gradients with rings: a scene with both smooth and sharp content."""
    zz, xx = torch.meshgrid(
        torch.linspace(-1, 1, h, dtype=torch.float64),
        torch.linspace(-1, 1, w, dtype=torch.float64),
        indexing="ij",
    )
    r = torch.sqrt(zz**2 + xx**2)
    ring = (torch.cos(8 * math.pi * r) > 0.3).double() * (r < 0.8).double()
    return torch.stack([0.5 + 0.5 * xx, 0.5 + 0.5 * zz, 0.3 + 0.7 * ring]).clamp(0, 1)


BUILTIN_SCENES = {"shapes": _shapes, "rings": _gradient_rings}


def builtin_scene(name: str, resolution: tuple[int, int] = (100, 100)) -> torch.Tensor:
    """A test scene (3, h, w) in [0, 1], float64, scene convention. Names: ``BUILTIN_SCENES``."""
    if name not in BUILTIN_SCENES:
        raise PeriscopeError(f"scene: unknown builtin {name!r}; expected one of {sorted(BUILTIN_SCENES)}")
    return BUILTIN_SCENES[name](*_resolution(resolution, "scene.resolution"))
