"""Photo input: one loader from camera RAW, 16-bit TIFF, 8-bit sRGB or float arrays to linear RGB.

:func:`load_photo` returns a :class:`Photo`: ``image`` (3, H, W) linear RGB, ``valid`` (1, H, W)
(False = saturated, outside the photo or otherwise unusable) and ``meta`` (JSON-serialisable).
Row 0 is the top of the camera's field of view, column 0 its smallest x.

Processing order: decode (per format, below) -> isolated impulse pixels (hot or dead sites,
fireflies) replaced by their neighbours' mean (:func:`repair_impulses`; count in
``meta["impulses"]``) -> white balance -> camera matrix -> negative values clipped to 0 (count in
``meta["negative_fraction"]``: black-level noise and colour matrices produce them; clipping is the
conventional, slightly biased choice) -> rectification from the FOV corners -> area binning to
``resolution``. A warning is given when less than half (``INSIDE_MIN``) of the
rectified FOV lies inside the photo, and, without corners, when the photo's aspect ratio differs
by more than 5 % (``ASPECT_TOLERANCE``) from the FOV's (``fov_aspect``, m / m; without it, from
``resolution``'s).

Formats (by file suffix):

- camera RAW (``.dng``, ``.nef``, ``.cr2``, ...) via rawpy: per-site black level, division by
  ``white - black``, saturation mask (normalised value >= ``saturation`` or raw >= white level),
  2 x 2 Bayer binning to R, mean of the two G, B (a binned pixel is invalid if any of its 4 sites is
  saturated), then division by exposure time x ISO / 100 when the file records them. Files that are
  not a 2 x 2 RGGB-type Bayer mosaic (Foveon, linear DNG, 4-channel stacks such as some NEFs) are
  refused.
- ``.tif``/``.tiff``, ``.png``, ``.jpg``/``.jpeg`` by pixel type: uint16 is linear (divided by
  65535); uint8 is sRGB-encoded (decoded with colour-science, with a warning: 8 bits lose the
  penumbra's faint contrast); float TIFF is linear as stored. 16-bit PNG is refused (Pillow reduces
  16-bit RGB PNG to 8 bits). RGBA drops the alpha channel. Integer data are masked at ``saturation``.
  The file's content, not its suffix, picks the reader. A TIFF must hold one RGB image: several
  pages or sub-images (a stack, a thumbnail, a camera RAW renamed .tif) and other colour models
  (grayscale, CMYK, palette, CFA mosaic) are refused.
- ``.npy``/``.npz`` float arrays, linear as stored, (H, W, 3) or (3, H, W) (channels-last wins when
  both fit); an ``.npz`` must hold one array or one named ``image``. A header declaring more than
  ``MAX_ARRAY_BYTES`` (4 GiB) or more data than the file holds is refused before reading.
- ``.mat`` (MATLAB v4-v7, or v7.3 through h5py): the variable ``image`` or the file's one numeric
  image array (or the one ``variable`` names). 2-D: an RGGB Bayer mosaic, binned as RAW is (the
  published experiments' files: ``image``, ``shutter_speed``, ``iterations``), or with
  ``mosaic=False`` a grayscale image (R = G = B); 3-D: RGB. Integer data scaled by their type's
  full range and masked at ``saturation`` (3-D uint8 sRGB-decoded), float data linear as stored;
  divided by ``shutter_speed`` x ``iterations`` (or ``averaged_iterations``) when the file has
  them (each must be one positive number). A plain HDF5 file without MATLAB's v7.3 header is
  refused (its array order is unknown).
- renders: OpenEXR ``.exr`` (half or float; the RGB or RGBA channels of the first part's data
  window, or of its one RGB layer, or of the layer named ``Combined`` when there are several, as
  Blender writes them; alpha dropped) and ``.pfm`` (Portable Float Map, colour ``PF``, rows stored
  bottom-up are flipped). Linear as stored.

Float data (float TIFF, arrays, renders) have no known full scale, so nothing is masked as
saturated; NaN or Inf is refused with the count.

Example:
    >>> import numpy as np, tempfile, pathlib
    >>> f = pathlib.Path(tempfile.mkdtemp()) / "p.npy"
    >>> np.save(f, np.ones((35, 49, 3)))
    >>> photo = load_photo(f, resolution=(5, 7))
    >>> tuple(photo.image.shape), bool(photo.valid.all()), photo.meta["format"]
    ((3, 5, 7), True, 'npy')
"""

from __future__ import annotations

import math
import warnings
import zipfile
import zlib
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from torchperiscope._checks import (
    PeriscopeError,
    check_batch,
    check_dtype,
    check_finite,
    check_positive,
    check_shape,
)
from torchperiscope.geometry import area_matrix

__all__ = [
    "Photo",
    "load_photo",
    "check_frame",
    "subtract_ambient",
    "flat_field",
    "rectify",
    "bin_area",
    "repair_impulses",
    "RAW_SUFFIXES",
]

RAW_SUFFIXES = frozenset(
    ".dng .nef .nrw .cr2 .cr3 .crw .arw .srf .sr2 .raf .orf .rw2 .pef .srw .3fr .iiq .erf .kdc .dcr "
    ".mos .mrw .rwl .raw".split()
)
_IMAGE_SUFFIXES = {".tif": "tiff", ".tiff": "tiff", ".png": "png", ".jpg": "jpeg", ".jpeg": "jpeg"}
_VALID_FRACTION = 0.999  # a resampled pixel is valid when at least this fraction of it is valid
INSIDE_MIN = 0.5  # warn when less than this fraction of the rectified FOV lies inside the photo
ASPECT_TOLERANCE = 1.05  # warn when binning without corners stretches the aspect ratio more than this
MAX_ARRAY_BYTES = 4 * 2**30  # .npy/.npz arrays declaring more are refused (a corrupt header, no photo)
_EIGHT_BIT_WARNING = (
    "8-bit sRGB input: quantization loses the penumbra's faint contrast; prefer RAW or 16-bit"
)


@dataclass
class Photo:
    """A linear photo of the wall: ``image`` (3, H, W), ``valid`` (1, H, W) bool, ``meta`` dict."""

    image: torch.Tensor
    valid: torch.Tensor
    meta: dict[str, Any] = field(default_factory=dict)


def load_photo(
    path: str | Path,
    *,
    resolution: Sequence[int] | None = None,
    corners: Sequence[Sequence[float]] | None = None,
    white_balance: Sequence[float] | None = None,
    camera_matrix: Sequence[Sequence[float]] | None = None,
    saturation: float = 0.98,
    dtype: torch.dtype = torch.float32,
    variable: str | Sequence[str] | None = None,
    mosaic: bool = True,
    fov_aspect: float | None = None,
    impulses: float | None = 8.0,
) -> Photo:
    """Load a photo of the wall as linear RGB (see the module docstring for formats and order).

    Args:
        path: RAW, TIFF, PNG, JPEG, ``.npy``, ``.npz``, ``.mat``, ``.exr`` or ``.pfm`` file.
        resolution: working (H, W) after area binning; None keeps the (rectified) native size.
        corners: pixel positions (x = column, y = row; integer = pixel centre) of the FOV's corners,
            top-left, top-right, bottom-right, bottom-left, on the decoded grid (for RAW the
            Bayer-binned one, half the sensor's size); the FOV is warped onto a grid whose pixel
            cells tile it exactly (see :func:`rectify`).
        white_balance: 3 positive gains multiplying R, G, B.
        camera_matrix: 3 x 3 matrix applied to each pixel's RGB after white balance.
        saturation: normalised level in (0, 1] at and above which integer data are saturated.
        dtype: floating dtype of ``image``.
        variable: a ``.mat`` file's variable to read; a sequence: the first of these names that the
            file holds, else the default (``image`` or the file's one numeric image array).
        mosaic: a ``.mat`` file's 2-D array is an RGGB Bayer mosaic (True) or a grayscale image
            (False, e.g. a ground-truth scene).
        fov_aspect: the FOV's width / height on the wall (m / m). Without ``corners`` the whole
            photo is the FOV, so its aspect ratio should be this one (a camera facing the wall);
            warned when it differs by more than ``ASPECT_TOLERANCE``. Without it, ``resolution``'s
            aspect stands in for it (square wall pixels).
        impulses: isolated pixels beyond all but one of their 8 neighbours by more than this many
            noise levels (hot or dead sensor sites, fireflies) are replaced by their neighbours'
            mean, on the decoded grid (:func:`repair_impulses`); None leaves them (a scene image).

    Returns:
        :class:`Photo` with ``meta`` keys ``path``, ``format``, ``encoding``, ``native_shape``,
        ``saturation``, ``saturated_fraction``, ``negative_fraction``, ``valid_fraction``,
        ``shape``, ``warnings`` and, when they apply, ``bayer_pattern``, ``black_level``,
        ``white_level``, ``exposure_time``, ``iso``, ``frames``, ``exposure_factor``, ``variable``
        (MATLAB), ``white_balance``,
        ``camera_matrix``, ``corners``, ``rectified_shape``, ``inside_fraction`` (the fraction of the
        rectified FOV inside the photo), ``cropped_to_even``, ``channels`` (EXR), ``impulses``
        (threshold, repaired pixel values per channel and their fraction; warned above
        ``IMPULSE_WARNING``).

    Raises:
        PeriscopeError: unreadable, unsupported or corrupt file (named), NaN/Inf, wrong array
            shape, empty image, every pixel saturated, corners far outside the photo, bad arguments.
    """
    path = Path(path)
    check_dtype(dtype, "dtype")
    if isinstance(saturation, bool) or not 0.0 < float(saturation) <= 1.0:
        raise PeriscopeError(f"saturation: expected a number in (0, 1], got {saturation!r}")
    if resolution is not None:
        _check_resolution(resolution)
    if impulses is not None:
        check_positive(impulses, "impulses")
    if not path.is_file():
        raise PeriscopeError(f"{path}: no such photo file")
    suffix = path.suffix.lower()
    meta: dict[str, Any] = {"path": str(path), "saturation": float(saturation), "warnings": []}
    if variable is not None and suffix != ".mat":
        raise PeriscopeError(f"variable: names a MATLAB variable, but {path} is not a .mat file")
    if suffix in RAW_SUFFIXES:
        image, valid = _read_raw(path, float(saturation), meta)
    elif suffix in _IMAGE_SUFFIXES:
        image, valid = _read_image(path, _IMAGE_SUFFIXES[suffix], float(saturation), meta)
    elif suffix in (".npy", ".npz"):
        image, valid = _read_array(path, meta)
    elif suffix == ".mat":
        image, valid = _read_mat(path, float(saturation), meta, variable, mosaic)
    elif suffix in _RENDER_READERS:
        image, valid = _float_image(_RENDER_READERS[suffix](path, meta), path, meta)
    else:
        supported = sorted(
            RAW_SUFFIXES | set(_IMAGE_SUFFIXES) | set(_RENDER_READERS) | {".npy", ".npz", ".mat"}
        )
        raise PeriscopeError(
            f"{path}: unsupported photo format {suffix!r}; expected one of {' '.join(supported)}"
        )
    meta["native_shape"] = list(image.shape[-2:])
    if image.numel() == 0:
        raise PeriscopeError(f"{path}: empty image ({image.shape[-2]} x {image.shape[-1]} pixels)")
    meta["saturated_fraction"] = float((~valid).double().mean())
    if not bool(valid.any()):
        raise PeriscopeError(f"{path}: every pixel is saturated (>= {saturation} of full scale)")
    if impulses is not None and min(image.shape[-2:]) >= 3:
        quantum = _srgb_steps(image) if meta.get("encoding") == "srgb8" else None
        image, hit = repair_impulses(image, valid, impulses, quantum)
        fraction = float(hit.double().mean())
        meta["impulses"] = {
            "threshold": float(impulses),
            "count": hit.sum((1, 2)).tolist(),
            "fraction": fraction,
        }
        if fraction > IMPULSE_WARNING:
            meta["warnings"].append(
                f"{int(hit.sum())} isolated pixel values ({100 * fraction:.2g} %) lay beyond all but at "
                f"most one of their 8 neighbours by more than {impulses:g} noise levels and were replaced "
                "by the others' mean: more than a sensor's hot pixels (a render with too few samples, a "
                "noisy or textured photo?)"
            )

    if white_balance is not None:
        gains = _as_tensor(white_balance, (3,), "white_balance")
        if bool((gains <= 0).any()):
            raise PeriscopeError(f"white_balance: expected 3 positive gains, got {list(white_balance)}")
        image = image * gains[:, None, None]
        meta["white_balance"] = gains.tolist()
    if camera_matrix is not None:
        matrix = _as_tensor(camera_matrix, (3, 3), "camera_matrix")
        image = torch.einsum("ij,jhw->ihw", matrix, image)
        meta["camera_matrix"] = matrix.tolist()
    meta["negative_fraction"] = float((image < 0).double().mean())
    image = image.clamp_min(0.0)

    if corners is not None:
        image, valid, inside = _rectify(image, valid, corners)
        meta["corners"] = [[float(v) for v in c] for c in corners]
        meta["rectified_shape"] = list(image.shape[-2:])
        meta["inside_fraction"] = inside
        if inside < INSIDE_MIN:
            meta["warnings"].append(_outside_message(inside, meta["native_shape"]))
    if resolution is not None:
        (h, w), (hh, ww) = resolution, image.shape[-2:]
        if h > hh or w > ww:
            raise PeriscopeError(
                f"{path}: resolution {tuple(resolution)} exceeds the photo's {(hh, ww)} "
                "(binning cannot upsample)"
            )
        if corners is None and fov_aspect is None:
            stretch = (w / h) / (ww / hh)
            if max(stretch, 1 / stretch) > ASPECT_TOLERANCE:
                meta["warnings"].append(
                    f"binning the {hh} x {ww} photo to {h} x {w} changes its aspect ratio by a factor "
                    f"{max(stretch, 1 / stretch):.3g} (warned above {ASPECT_TOLERANCE}): the whole photo "
                    "is taken as the FOV; give corners to select the wall's FOV"
                )
        image, valid = bin_area(image, valid, resolution)
    if corners is None and fov_aspect is not None:
        hh, ww = meta["native_shape"]
        stretch = check_positive(fov_aspect, "fov_aspect") / (ww / hh)
        if max(stretch, 1 / stretch) > ASPECT_TOLERANCE:
            meta["warnings"].append(
                f"the whole {hh} x {ww} photo (width / height {ww / hh:.3g}) is taken as the wall's FOV, "
                f"whose width / height is {fov_aspect:.3g} (wall.x and wall.z spans), a factor "
                f"{max(stretch, 1 / stretch):.3g} apart (warned above {ASPECT_TOLERANCE}): give "
                "photo.corners to select the FOV in the photo, or check wall.x and wall.z"
            )
    if not bool(valid.any()):
        raise PeriscopeError(f"{path}: no valid pixel left after rectification and binning")
    meta["shape"] = list(image.shape[-2:])
    meta["valid_fraction"] = float(valid.double().mean())
    peak, info = float(image.abs().max()), torch.finfo(dtype)
    if peak > 0 and not info.tiny < peak * peak < info.max:  # squares (the fits' energies) normal
        size = "large" if peak * peak >= info.max else "small"
        raise PeriscopeError(
            f"{path}: values up to {peak:.3g}, too {size} for {dtype} (the fits square them; its normal "
            f"range is {info.tiny:.3g} to {info.max:.3g}): rescale the data (linear units are arbitrary)"
        )
    for message in meta["warnings"]:
        warnings.warn(f"{path}: {message}", UserWarning, stacklevel=2)
    return Photo(image.to(dtype), valid, meta)


def rectify(
    image: torch.Tensor, valid: torch.Tensor | None, corners: Sequence[Sequence[float]]
) -> tuple[torch.Tensor, torch.Tensor]:
    """Warp the quadrilateral ``corners`` of ``image`` (C, H, W) onto an upright grid (kornia).

    ``corners`` are (x = column, y = row) pixel positions, integer = pixel centre, ordered top-left,
    top-right, bottom-right, bottom-left, and must form a convex quadrilateral. The output has
    ``round(max(top, bottom edge length))`` columns and ``round(max(left, right))`` rows; its pixel
    cells tile the quadrilateral exactly (output corner (-0.5, -0.5) <- top-left corner). Bilinear
    sampling; ``valid`` (1, H, W) bool (None = all valid) is warped bilinearly and thresholded at
    0.999, so pixels touching invalid ones or lying outside the photo are invalid. Warns when less
    than ``INSIDE_MIN`` of the output lies inside the photo; refuses corners making an edge longer
    than twice the photo's longer side.

    Returns:
        (image (C, h, w), valid (1, h, w) bool).
    """
    out, v, inside = _rectify(image, valid, corners)
    if inside < INSIDE_MIN:
        warnings.warn(_outside_message(inside, list(image.shape[-2:])), UserWarning, stacklevel=2)
    return out, v


def _outside_message(inside: float, shape: list[int]) -> str:
    return (
        f"only {inside:.1%} of the rectified FOV lies inside the {shape[0]} x {shape[1]} photo (warned "
        f"below {INSIDE_MIN:.0%}); the rest is invalid: check the corners"
    )


def _rectify(
    image: torch.Tensor, valid: torch.Tensor | None, corners: Sequence[Sequence[float]]
) -> tuple[torch.Tensor, torch.Tensor, float]:
    """:func:`rectify`, and the fraction of the output inside the photo."""
    from kornia.geometry.transform import get_perspective_transform, warp_perspective

    dims = check_shape(image, ["C", "H", "W"], "image")
    valid = _valid_or_ones(valid, dims["H"], dims["W"], image.device)
    c = _as_tensor(corners, (4, 2), "corners").to(image.device)
    edges = c.roll(-1, dims=0) - c
    cross = edges[:, 0] * edges.roll(-1, dims=0)[:, 1] - edges[:, 1] * edges.roll(-1, dims=0)[:, 0]
    if not bool((cross > 0).all()):
        raise PeriscopeError(
            "corners: expected a convex quadrilateral ordered top-left, top-right, bottom-right, "
            f"bottom-left (x = column, y = row), got {c.tolist()}"
        )
    lengths = edges.norm(dim=1)  # top, right, bottom, left
    longest = max(dims["H"], dims["W"])
    if float(lengths.max()) > 2 * longest:
        raise PeriscopeError(
            f"corners: an edge of the FOV is {float(lengths.max()):.4g} pixels long, more than twice the "
            f"photo's longer side ({longest}): expected corners on or near the {dims['H']} x {dims['W']} "
            f"photo, got {c.tolist()}"
        )
    w = max(1, round(float(torch.maximum(lengths[0], lengths[2]))))
    h = max(1, round(float(torch.maximum(lengths[1], lengths[3]))))
    dst = c.new_tensor([[-0.5, -0.5], [w - 0.5, -0.5], [w - 0.5, h - 0.5], [-0.5, h - 0.5]])
    m = get_perspective_transform(c[None], dst[None]).to(image.dtype)
    kwargs = {"mode": "bilinear", "padding_mode": "zeros", "align_corners": True}
    out = warp_perspective(image[None], m, (h, w), **kwargs)[0]
    masks = torch.cat([valid, torch.ones_like(valid)])[None].to(image.dtype)  # valid, inside the photo
    masks = warp_perspective(masks, m, (h, w), **kwargs)[0] >= _VALID_FRACTION
    return out, masks[:1], float(masks[1].double().mean())


def bin_area(
    image: torch.Tensor, valid: torch.Tensor | None, resolution: Sequence[int]
) -> tuple[torch.Tensor, torch.Tensor]:
    """Area-bin ``image`` (C, H, W) to ``resolution`` (h, w) <= (H, W), averaging valid pixels only.

    Exact fractional-area weights, so the mean of a fully valid image is preserved for any factor
    (an integer factor is plain mean pooling). A binned pixel is valid when >= 0.999 of its area is
    valid; one with no valid area keeps the plain area mean. ``valid`` (1, H, W) bool, None = all.

    Returns:
        (image (C, h, w), valid (1, h, w) bool).
    """
    dims = check_shape(image, ["C", "H", "W"], "image")
    valid = _valid_or_ones(valid, dims["H"], dims["W"], image.device)
    h, w = _check_resolution(resolution, (dims["H"], dims["W"]))
    if (h, w) == (dims["H"], dims["W"]):
        return image, valid
    rows = area_matrix(h, dims["H"], image.dtype, image.device)
    cols = area_matrix(w, dims["W"], image.dtype, image.device)
    weight = valid.to(image.dtype)
    area = rows @ weight @ cols.T
    plain = rows @ image @ cols.T
    masked = rows @ (image * weight) @ cols.T
    out = torch.where(area > 0, masked / area.clamp_min(torch.finfo(image.dtype).tiny), plain)
    return out, area >= _VALID_FRACTION


def _check_resolution(resolution: Sequence[int], limit: tuple[int, int] | None = None) -> tuple[int, int]:
    """(h, w) of positive ints, at most ``limit`` (binning cannot upsample)."""
    ok = (
        isinstance(resolution, Sequence)
        and len(resolution) == 2
        and all(isinstance(n, int) and not isinstance(n, bool) and n >= 1 for n in resolution)
    )
    if not ok or (limit is not None and (resolution[0] > limit[0] or resolution[1] > limit[1])):
        bound = "" if limit is None else f" at most the photo's size {limit}"
        raise PeriscopeError(f"resolution: expected 2 positive integers (H, W){bound}, got {resolution!r}")
    return resolution[0], resolution[1]


def _valid_or_ones(valid: torch.Tensor | None, h: int, w: int, device: torch.device) -> torch.Tensor:
    if valid is None:
        return torch.ones(1, h, w, dtype=torch.bool, device=device)
    check_shape(valid, [1, h, w], "valid")
    return valid.bool()


def _as_tensor(value: Any, shape: tuple[int, ...], name: str) -> torch.Tensor:
    try:
        t = torch.as_tensor(np.asarray(value, dtype=np.float64))
    except (TypeError, ValueError):
        raise PeriscopeError(f"{name}: expected numbers of shape {shape}, got {value!r}") from None
    if tuple(t.shape) != shape:
        raise PeriscopeError(f"{name}: expected shape {shape}, got {tuple(t.shape)}")
    check_finite(t, name)
    return t


# ---------------------------------------------------------------- RAW
def _read_raw(path: Path, saturation: float, meta: dict[str, Any]) -> tuple[torch.Tensor, torch.Tensor]:
    import rawpy

    try:
        with rawpy.imread(str(path)) as raw:
            pattern = raw.raw_pattern
            if raw.raw_type != rawpy.RawType.Flat or pattern is None or pattern.shape != (2, 2):
                shape = tuple(raw.raw_image_visible.shape)
                raise PeriscopeError(
                    f"{path}: not a 2x2 Bayer mosaic (LibRaw gives a {shape} array, colour pattern "
                    f"{None if pattern is None else pattern.tolist()}); convert it to a linear 16-bit TIFF"
                )
            data = raw.raw_image_visible.copy()  # a view into LibRaw's buffer: copy inside `with`
            colors = raw.raw_colors_visible.copy()
            sizes = raw.sizes
            black = np.asarray(raw.black_level_per_channel, dtype=np.float64)
            white = float(raw.white_level)
            desc = raw.color_desc.decode("ascii", "replace")
            other = getattr(raw, "other", None)
    except rawpy.LibRawError as e:
        detail = e.args[0].decode("ascii", "replace") if e.args and isinstance(e.args[0], bytes) else str(e)
        raise PeriscopeError(f"{path}: cannot read the RAW file ({type(e).__name__}: {detail})") from None

    crop = [int(getattr(sizes, k, 0) or 0) for k in ("crop_top_margin", "crop_left_margin")]
    crop += [int(getattr(sizes, k, 0) or 0) for k in ("crop_height", "crop_width")]
    top, left, ch, cw = crop
    if ch > 0 and cw > 0 and (top, left, ch, cw) != (0, 0, *data.shape):
        # the file's default crop (DNG DefaultCropOrigin / Size): the sensor's edges beyond it may be
        # dead or masked (the Blackmagic sample's last 4 columns read 0, below its black level)
        if top + ch > data.shape[0] or left + cw > data.shape[1]:
            raise PeriscopeError(f"{path}: its crop {crop} exceeds the sensor area {data.shape}")
        data, colors = data[top : top + ch, left : left + cw], colors[top : top + ch, left : left + cw]
        meta["raw_crop"] = crop  # top, left, height, width (sensor pixels)
    h, w = data.shape[0] // 2 * 2, data.shape[1] // 2 * 2
    if (h, w) != data.shape:
        meta["cropped_to_even"] = True
        data, colors = data[:h, :w], colors[:h, :w]
    site_colors = colors[:2, :2]
    if not np.array_equal(colors, np.tile(site_colors, (h // 2, w // 2))):
        raise PeriscopeError(f"{path}: not a 2x2 Bayer mosaic (the colour filter pattern varies)")
    letters = [desc[c] if c < len(desc) else "?" for c in site_colors.ravel()]
    if sorted(letters) != ["B", "G", "G", "R"]:
        raise PeriscopeError(
            f"{path}: unsupported colour filter pattern {''.join(letters)} (expected R, G, G, B)"
        )

    site_black = [black[c] for c in site_colors.ravel()]  # = black_level_per_channel[raw_colors_visible]
    image, saturated = _bin_bayer(data, letters, site_black, white, saturation)

    shutter = float(getattr(other, "shutter_speed", 0.0) or 0.0)
    iso = float(getattr(other, "iso_speed", 0.0) or 0.0)
    factor = (1.0 / shutter if shutter > 0 else 1.0) * (100.0 / iso if iso > 0 else 1.0)
    meta.update(
        format="raw",
        encoding="bayer",
        bayer_pattern="".join(letters),
        black_level=black.tolist(),
        white_level=white,
        exposure_time=shutter if shutter > 0 else None,
        iso=iso if iso > 0 else None,
        exposure_factor=factor,
    )
    return image * factor, ~saturated[None]


def _bin_bayer(
    data: np.ndarray, letters: list[str], black: Sequence[float], white: float | None, saturation: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """R, the mean of the two G, B (3, h/2, w/2) float64 from an even-sized 2 x 2 mosaic whose
    sites are ``letters`` (row-major), each site normalised as ``(v - black[k]) / (white -
    black[k])``, and the binned pixels (h/2, w/2) with a site at ``white`` or at ``saturation`` of
    full scale (``white`` None: float data as stored, none saturated)."""
    planes: dict[str, list[torch.Tensor]] = {"R": [], "G": [], "B": []}
    saturated = torch.zeros(data.shape[0] // 2, data.shape[1] // 2, dtype=torch.bool)
    for k, letter in enumerate(letters):
        i, j = divmod(k, 2)
        site = torch.from_numpy(data[i::2, j::2].astype(np.float64))
        if white is not None:
            norm = (site - black[k]) / (white - black[k])
            saturated |= (site >= white) | (norm >= saturation)
            site = norm
        planes[letter].append(site)
    return torch.stack([planes["R"][0], (planes["G"][0] + planes["G"][1]) / 2, planes["B"][0]]), saturated


# ---------------------------------------------------------------- TIFF / PNG / JPEG
_IMAGE_MAGIC = {b"II*\0": "tiff", b"MM\0*": "tiff", b"II+\0": "tiff", b"MM\0+": "tiff"}
_IMAGE_MAGIC |= {b"\x89PNG\r\n\x1a\n": "png", b"\xff\xd8\xff": "jpeg"}


def _read_image(
    path: Path, kind: str, saturation: float, meta: dict[str, Any]
) -> tuple[torch.Tensor, torch.Tensor]:
    with open(path, "rb") as f:
        head = f.read(25)
    kind = next((k for magic, k in _IMAGE_MAGIC.items() if head.startswith(magic)), kind)  # not the suffix
    if kind == "png" and head[12:16] == b"IHDR" and head[24] == 16:
        raise PeriscopeError(
            f"{path}: 16-bit PNG is not supported (Pillow reduces 16-bit RGB to 8 bits); save a 16-bit TIFF"
        )
    try:
        if kind == "tiff":
            arr = _read_tiff(path)
        else:
            import imageio.v3 as iio

            arr = iio.imread(path, plugin="pillow")
    except PeriscopeError:
        raise
    except Exception as e:  # readers raise many types (OSError, ValueError, TiffFileError, ...)
        raise PeriscopeError(f"{path}: cannot read the image ({type(e).__name__}: {e})") from None
    arr = np.asarray(arr)
    if arr.ndim == 3 and arr.shape[-1] == 4:
        arr = arr[..., :3]
    meta["format"] = kind
    if np.issubdtype(arr.dtype, np.floating):
        return _float_image(arr, path, meta)
    if arr.dtype not in (np.uint8, np.uint16):
        raise PeriscopeError(f"{path}: unsupported pixel type {arr.dtype} (expected uint8, uint16 or float)")
    image = _channels_first(arr, path)
    if arr.dtype == np.uint16:
        meta["encoding"] = "linear16"
        image = image / 65535.0
    else:
        meta["encoding"] = "srgb8"
        meta["warnings"].append(_EIGHT_BIT_WARNING)
        image = torch.from_numpy(_srgb_decode(image.numpy() / 255.0))
    return image, ~(image >= saturation).any(dim=0, keepdim=True)


def _read_tiff(path: Path) -> np.ndarray:
    """(H, W, 3 or 4) from a TIFF holding one RGB image (no other page or sub-image)."""
    import tifffile

    with tifffile.TiffFile(path) as tif:
        page, n = tif.pages[0], len(tif.pages) + len(tif.pages[0].subifds or ())
        raw = page.is_reduced or page.subifds or page.photometric == tifffile.PHOTOMETRIC.CFA
        hint = "; a camera RAW file? give it its RAW suffix (.nef, .dng, ...)" if raw else ""
        if n > 1:
            sizes = ", ".join(f"{'x'.join(map(str, p.shape))} {p.dtype}" for p in tif.pages[:4])
            raise PeriscopeError(
                f"{path}: expected a TIFF holding one image, found {n} (pages and sub-images; pages: "
                f"{sizes}{', ...' if len(tif.pages) > 4 else ''}){hint}"
            )
        model = getattr(page.photometric, "name", page.photometric)
        if page.photometric != tifffile.PHOTOMETRIC.RGB or page.samplesperpixel not in (3, 4):
            raise PeriscopeError(
                f"{path}: expected an RGB or RGBA TIFF, found colour model {model} with "
                f"{page.samplesperpixel} samples per pixel{hint}"
            )
        arr = page.asarray()
        return np.moveaxis(arr, 0, -1) if page.planarconfig == tifffile.PLANARCONFIG.SEPARATE else arr


def _srgb_steps(image: torch.Tensor) -> torch.Tensor:
    """The quantization step (C, H, W) of 8-bit sRGB values decoded to linear ``image``: the larger
    linear difference to the neighbouring codes."""
    import colour

    code = np.rint(np.asarray(colour.cctf_encoding(image.numpy(), function="sRGB")) * 255)
    at = _srgb_decode(code / 255)
    up = _srgb_decode(np.minimum(code + 1, 255) / 255) - at
    down = at - _srgb_decode(np.maximum(code - 1, 0) / 255)
    return torch.from_numpy(np.maximum(up, down))


def _srgb_decode(v: np.ndarray) -> np.ndarray:
    """sRGB-encoded values in [0, 1] to linear (IEC 61966-2-1) with colour-science."""
    import colour

    return np.asarray(colour.cctf_decoding(v, function="sRGB"), dtype=np.float64)


# ---------------------------------------------------------------- arrays
def _read_array(path: Path, meta: dict[str, Any]) -> tuple[torch.Tensor, torch.Tensor]:
    with open(path, "rb") as f:
        head = f.read(6)
    try:
        if head == b"\x93NUMPY":
            with open(path, "rb") as f:
                arr = _read_npy(f, path.stat().st_size, str(path))
            meta["format"] = "npy"
        elif head.startswith(b"PK"):
            with zipfile.ZipFile(path) as z:
                members = {m.removesuffix(".npy"): m for m in z.namelist()}
                names = list(members)
                if "image" not in names and len(names) != 1:
                    raise PeriscopeError(f"{path}: expected one array or one named 'image', found {names}")
                name = "image" if "image" in names else names[0]
                with z.open(members[name]) as f:
                    arr = _read_npy(f, z.getinfo(members[name]).file_size, f"{path}: '{name}'")
            meta["format"] = "npz"
        else:
            raise PeriscopeError(f"{path}: not a NumPy file (no .npy magic string, not an .npz archive)")
    except PeriscopeError:
        raise
    except (OSError, ValueError, EOFError, RuntimeError, zipfile.BadZipFile, zlib.error) as e:
        raise PeriscopeError(f"{path}: cannot read the array ({type(e).__name__}: {e})") from None
    if not np.issubdtype(arr.dtype, np.floating):
        raise PeriscopeError(f"{path}: expected a float array, got dtype {arr.dtype}")
    return _float_image(arr, path, meta)


def _read_npy(f, size: int, name: str) -> np.ndarray:
    """The array of an open ``.npy`` stream of ``size`` bytes, its header checked before reading:
    at most ``MAX_ARRAY_BYTES``, and no more data than the stream holds."""
    fmt = np.lib.format
    version = fmt.read_magic(f)
    shape, _, dtype = (fmt.read_array_header_1_0 if version == (1, 0) else fmt.read_array_header_2_0)(f)
    nbytes, left = math.prod(shape) * dtype.itemsize, size - f.tell()
    if nbytes > MAX_ARRAY_BYTES:
        raise PeriscopeError(
            f"{name}: the header declares a {shape} {dtype} array of {nbytes / 2**30:.3g} GiB, more than "
            f"the {MAX_ARRAY_BYTES / 2**30:g} GiB read"
        )
    if nbytes > left:
        raise PeriscopeError(
            f"{name}: truncated array: the header declares {shape} {dtype} ({nbytes} bytes), the file "
            f"holds {left} bytes of data"
        )
    f.seek(0)
    return fmt.read_array(f, allow_pickle=False)


def _float_image(arr: np.ndarray, path: Path, meta: dict[str, Any]) -> tuple[torch.Tensor, torch.Tensor]:
    """A linear float array (H, W, 3) or (3, H, W): finite, no saturation mask."""
    meta["encoding"] = "float"
    image = _channels_first(arr, path)
    check_finite(image, str(path))
    return image, torch.ones(1, *image.shape[-2:], dtype=torch.bool)


# ---------------------------------------------------------------- MATLAB
def _read_mat(
    path: Path,
    saturation: float,
    meta: dict[str, Any],
    variable: str | Sequence[str] | None = None,
    mosaic: bool = True,
) -> tuple[torch.Tensor, torch.Tensor]:
    """A MATLAB file's ``variable`` (see :func:`load_photo`; by default ``image`` or the file's one
    numeric image array). A 2-D array is an RGGB Bayer mosaic (the published experiments' files),
    binned 2 x 2 as a RAW file is, or with ``mosaic`` False a grayscale image; a 3-D one RGB.
    Integer data are scaled by their type's full range and masked at ``saturation`` (3-D uint8 is
    sRGB-encoded, as in an 8-bit image file); float data are linear as stored. With
    ``shutter_speed`` (and ``iterations`` or ``averaged_iterations``), each one positive number,
    the image is divided by their product, as the published loader normalises exposures."""
    variables = _mat_variables(path)

    def is_image(v: np.ndarray) -> bool:
        return v.dtype.kind in "uif" and v.ndim in (2, 3) and min(v.shape[:2]) > 1

    images = [k for k, v in variables.items() if is_image(v)]
    if isinstance(variable, str):
        if variable not in variables:
            raise PeriscopeError(
                f"{path}: expected a numeric image array named {variable!r}, found {sorted(variables)}"
            )
        name = variable
    else:
        name = next((k for k in variable or () if k in variables), None)
        if name is None and "image" not in variables and len(images) != 1:
            raise PeriscopeError(
                f"{path}: expected a variable 'image' or one numeric image array, found {sorted(variables)}"
            )
        name = name or ("image" if "image" in variables else images[0])
    arr = variables[name]
    if not is_image(arr):
        raise PeriscopeError(
            f"{path}: expected {name!r} to be a real 2-D (Bayer mosaic) or 3-D (RGB) numeric array of at "
            f"least 2 x 2, found {_describe(arr)}"
        )
    if arr.ndim == 2 and not mosaic:
        arr = np.repeat(arr[..., None], 3, axis=2)
    full = float(np.iinfo(arr.dtype).max) if arr.dtype.kind in "ui" else None
    if full is None:
        check_finite(torch.from_numpy(arr), f"{path}: '{name}'")
    meta.update(format="mat", variable=name)
    if arr.ndim == 2:
        h, w = arr.shape[0] // 2 * 2, arr.shape[1] // 2 * 2
        if (h, w) != arr.shape:
            meta["cropped_to_even"] = True
        image, saturated = _bin_bayer(arr[:h, :w], list("RGGB"), [0.0] * 4, full, saturation)
        meta.update(encoding="bayer", bayer_pattern="RGGB")
    else:
        image = _channels_first(arr, path) / (full or 1.0)
        saturated = (image >= saturation).any(dim=0) & (full is not None)
        meta["encoding"] = "float" if full is None else f"linear{8 * arr.dtype.itemsize}"
        if arr.dtype == np.uint8:  # as 8-bit images: sRGB-encoded (a displayed picture)
            meta["encoding"] = "srgb8"
            meta["warnings"].append(_EIGHT_BIT_WARNING)
            image = torch.from_numpy(_srgb_decode(image.numpy()))
    meta["white_level"] = full

    def positive(key: str) -> float | None:
        v = variables.get(key)
        if v is None:
            return None
        x = float(v.ravel()[0]) if v.dtype.kind in "uif" and v.size == 1 else math.nan
        if not 0 < x < math.inf:
            raise PeriscopeError(f"{path}: expected {key!r} to be one positive number, found {_describe(v)}")
        return x

    shutter = positive("shutter_speed")
    averaged, iterations = positive("averaged_iterations"), positive("iterations")
    frames = averaged or iterations or 1.0
    factor = 1.0 / (shutter * frames) if shutter is not None else 1.0
    meta.update(exposure_time=shutter, frames=frames if shutter is not None else None, exposure_factor=factor)
    return image * factor, ~saturated[None]


def _describe(v: np.ndarray) -> str:
    """A MATLAB variable for a message: its value when one number, else its kind and shape."""
    if v.dtype.kind in "uif" and v.size == 1:
        return repr(float(v.ravel()[0]))
    if v.dtype.kind in "US":
        return f"text {' '.join(str(t) for t in v.ravel()[:4])!r}"
    kind = {"c": "complex", "b": "logical", "O": "cell", "V": "struct"}.get(v.dtype.kind, str(v.dtype))
    return f"a {kind} array of shape {v.shape}"


def _mat_variables(path: Path) -> dict[str, np.ndarray]:
    """The arrays of a MATLAB file, v4 to v7 (scipy) or v7.3 (HDF5, h5py), in MATLAB's (row,
    column) order."""
    import scipy.io

    with open(path, "rb") as f:
        if f.read(8) == b"\x89HDF\r\n\x1a\n":  # v7.3 files start with MATLAB's 512-byte header
            raise PeriscopeError(
                f"{path}: not a MATLAB file but plain HDF5 (no MATLAB v7.3 header, so its array order is "
                "unknown); save it from MATLAB (save -v7.3) or as .npy"
            )
    try:
        return {k: np.asarray(v) for k, v in scipy.io.loadmat(path).items() if not k.startswith("__")}
    except NotImplementedError:  # scipy: "use HDF reader for matlab v7.3 files"
        pass
    except Exception as e:  # scipy raises ValueError, MatReadError, TypeError ... on corrupt files
        raise PeriscopeError(f"{path}: cannot read the MATLAB file ({type(e).__name__}: {e})") from None
    import h5py

    try:
        with h5py.File(path, "r") as f:  # HDF5 keeps MATLAB's column-major arrays transposed
            return {k: np.asarray(d).T for k, d in f.items() if isinstance(d, h5py.Dataset)}
    except Exception as e:
        raise PeriscopeError(f"{path}: cannot read the MATLAB v7.3 file ({type(e).__name__}: {e})") from None


# ---------------------------------------------------------------- renders
def _read_exr(path: Path, meta: dict[str, Any]) -> np.ndarray:
    """(H, W, 3) from an OpenEXR file's first part (see the module docstring for the channel rule)."""
    try:
        import OpenEXR
    except ImportError:
        raise PeriscopeError(
            f"{path}: reading .exr needs the OpenEXR package (pip install OpenEXR)"
        ) from None
    try:
        with OpenEXR.File(str(path)) as f:
            channels = {name: np.asarray(c.pixels) for name, c in f.channels().items()}
            windows = [np.concatenate(f.header()[k]).tolist() for k in ("dataWindow", "displayWindow")]
            parts = len(f.parts)
    except Exception as e:  # the bindings raise RuntimeError and others for unreadable files
        raise PeriscopeError(f"{path}: cannot read the EXR file ({type(e).__name__}: {e})") from None
    rgb = {name: a for name, a in channels.items() if a.ndim == 3 and a.shape[-1] in (3, 4)}
    if len(rgb) > 1:
        rgb = {name: a for name, a in rgb.items() if name.rsplit(".", 1)[-1] == "Combined"} or rgb
    if len(rgb) != 1:
        found = sorted(channels)
        raise PeriscopeError(
            f"{path}: expected one RGB or RGBA layer (or one named 'Combined'), found channels {found}"
        )
    ((name, arr),) = rgb.items()
    if parts > 1:
        meta["warnings"].append(f"{parts} parts in the file; the first is read")
    if windows[0] != windows[1]:
        meta["warnings"].append(
            f"data window {windows[0]} differs from the display window {windows[1]}; the data window is read"
        )
    meta.update(format="exr", channels=name, data_window=windows[0])
    return arr[..., :3]


def _read_pfm(path: Path, meta: dict[str, Any]) -> np.ndarray:
    """(H, W, 3) from a colour Portable Float Map (``PF``, rows bottom-up, scale sign = byte order)."""
    data = path.read_bytes()
    fields, pos = [], 0
    while len(fields) < 4 and pos < min(len(data), 256):  # magic, width, height, scale
        end = pos
        while end < len(data) and not data[end : end + 1].isspace():
            end += 1
        if end > pos:
            fields.append(data[pos:end])
        pos = end + 1
    try:
        magic, w, h, scale = fields[0], int(fields[1]), int(fields[2]), float(fields[3])
    except (IndexError, ValueError):
        raise PeriscopeError(f"{path}: not a Portable Float Map (a header 'PF width height scale')") from None
    if magic != b"PF":
        detail = "grayscale ('Pf'); expected colour 'PF'" if magic == b"Pf" else f"magic {magic[:8]!r}"
        raise PeriscopeError(f"{path}: unsupported Portable Float Map, {detail}")
    if w < 1 or h < 1 or not (math.isfinite(scale) and scale != 0):
        raise PeriscopeError(f"{path}: bad Portable Float Map header ({w} x {h}, scale {scale})")
    size = w * h * 3
    if len(data) - pos < 4 * size:
        raise PeriscopeError(
            f"{path}: truncated Portable Float Map ({len(data) - pos} bytes of pixels, expected {4 * size})"
        )
    arr = np.frombuffer(data, dtype="<f4" if scale < 0 else ">f4", count=size, offset=pos)
    meta["format"] = "pfm"
    return arr.reshape(h, w, 3)[::-1]


_RENDER_READERS = {".exr": _read_exr, ".pfm": _read_pfm}


def _channels_first(arr: np.ndarray, path: Path) -> torch.Tensor:
    """(H, W, 3) or (3, H, W) -> float64 tensor (3, H, W); channels-last wins when both fit."""
    if arr.ndim == 3 and arr.shape[-1] == 3:
        arr = np.moveaxis(arr, -1, 0)
    elif not (arr.ndim == 3 and arr.shape[0] == 3):
        raise PeriscopeError(
            f"{path}: expected an RGB array of shape (H, W, 3) or (3, H, W), got {arr.shape}"
        )
    return torch.from_numpy(np.ascontiguousarray(arr, dtype=np.float64))


SPREAD = 3.0  # an impulse lies beyond its 7 other neighbours by more than this many times their range
IMPULSE_WARNING = 1e-3  # warn when more than this fraction of the pixel values were repaired as impulses


def repair_impulses(
    image: torch.Tensor,
    valid: torch.Tensor | None = None,
    threshold: float = 8.0,
    quantum: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Replace isolated impulse pixels -- hot, dead or stuck sensor sites, a render's fireflies -- by
    the mean of their neighbours, per channel.

    A pixel value is an impulse when it lies above all its 8 neighbours but (at most) the largest,
    or below all but the smallest -- so that two adjacent impulses are found too -- by more than
    ``SPREAD`` times those 7 neighbours' own range and by more than ``threshold`` times the noise
    there: the channel's white-noise level (:func:`~torchperiscope.analysis.noise_sigma`, robust),
    times ``sqrt(m / median m)`` where the neighbours' level ``m`` is above its median (shot noise
    grows with the level), at least ``1e-3 m`` (a noise-free render) and at least the data's
    ``quantum`` (an 8-bit photo's flat areas read one code apart). It is replaced by the mean of
    those 7. Then the same rule on sums of 3 x 3 blocks, at each of the 9 alignments of the block
    grid, finds fireflies a renderer splatted over its reconstruction filter (a Gaussian of 0.5 px
    puts 62 % in the centre pixel, 8 % in each edge neighbour); such a block is set to the level of
    its 7 others, and what a block caught off centre leaves (a row or column of the splat) goes by
    the pixel rule once more. Edges and corners of a shadow, one-pixel lines (but their last
    pixel) and texture within its own range are kept; three impulses in a row, and a splat on a
    hard shadow edge, are not all found. Binned, one impulse
    of ``a`` shifts its k x k bin by ``a / k^2``: a firefly a thousand times the wall's level spoils
    a 126^2 bin of a 1008^2 render fifteen times over, while masking it would drop the whole bin
    (:func:`bin_area`). On the image's border the neighbours are mirrored; a pixel next to one that
    is not ``valid`` is kept as it is.

    Args:
        image: (C, H, W) linear image, H, W >= 3.
        valid: optional (1, H, W) bool mask (False: saturated or unusable, never repaired nor used).
        threshold: noise multiples (> 0).
        quantum: optional (C | 1, H, W) quantization step of each value (linear units: the
            difference to the next code), or None.

    Returns:
        ``(repaired (C, H, W), impulses (C, H, W) bool)``, the image's dtype.

    Example:
        >>> y = torch.full((1, 5, 5), 0.5, dtype=torch.float64)
        >>> y[0, 2, 2] = 40.0  # a firefly
        >>> fixed, hit = repair_impulses(y)
        >>> float(fixed[0, 2, 2]), int(hit.sum())
        (0.5, 1)
    """
    from torchperiscope.analysis import noise_sigma

    dims = check_shape(image, ["C", "H", "W"], "image")
    check_finite(image, "image")
    threshold = check_positive(threshold, "threshold")
    if dims["H"] < 3 or dims["W"] < 3:
        raise PeriscopeError(f"image: expected at least 3 x 3 pixels, got {dims['H']} x {dims['W']}")
    v = _valid_or_ones(valid, dims["H"], dims["W"], image.device)
    if quantum is not None:
        check_shape(quantum, ["C", dims["H"], dims["W"]], "quantum")
        check_batch(quantum, dims["C"], "quantum", " (the image's channels)")
        quantum = quantum.to(device=image.device, dtype=torch.float64).expand_as(image)
    out, hits = image.clone(), torch.zeros(image.shape, dtype=torch.bool, device=image.device)
    for c in range(dims["C"]):  # a channel at a time: a 4096^2 render's temporaries stay ~1 GB
        y = image[c : c + 1].double()
        sigma = float(noise_sigma(y[None], v[None])[0, 0]) if int(v.sum()) >= 100 else 0.0
        q = None if quantum is None else quantum[c : c + 1]
        value, hit = _impulses(y, v, threshold, sigma, q)
        y, splats = _splats(torch.where(hit, value, y), v, threshold, sigma, q)
        if bool(splats.any()):  # a splat's row or column left over
            value, rest = _impulses(y, v, threshold, sigma, q)
            y, splats = torch.where(rest, value, y), splats | rest
        out[c : c + 1] = y.to(image.dtype)
        hits[c : c + 1] = hit | splats
    return out, hits


def _splats(y: torch.Tensor, v: torch.Tensor, threshold: float, sigma: float, quantum=None):
    """Impulses spread over about 3 x 3 pixels (a renderer splatting a firefly over its
    reconstruction filter: 62 % in the centre, 8 % in each edge neighbour for a Gaussian of 0.5 px)
    on one channel (1, H, W): the rule of :func:`_impulses` on sums of 3 x 3 blocks, at each of the
    9 alignments of the block grid (noise 3 sigma, steps 3 quantum); a block found is set to its
    7 others' mean level. Border blocks are not judged: mirrored, a smooth photo's falloff peaking
    on its border reads as a block impulse on a 63^2 photo. Returns the image and the pixels set."""
    H, W = y.shape[-2:]
    y, hits = y.clone(), torch.zeros_like(y, dtype=torch.bool)

    def up(t):  # a block's value on its 3 x 3 pixels
        return t.repeat_interleave(3, -2).repeat_interleave(3, -1)

    for a, b in [(a, b) for a in range(3) for b in range(3)]:
        h, w = (H - a) // 3, (W - b) // 3
        if h < 3 or w < 3:
            continue
        at = (slice(None), slice(a, a + 3 * h), slice(b, b + 3 * w))
        blocks = torch.nn.functional.avg_pool2d(y[at][None], 3)[0] * 9
        ok = torch.nn.functional.avg_pool2d(v[at].double()[None], 3)[0] > 1 - 1e-9  # all 9 valid
        q = None if quantum is None else 3 * torch.nn.functional.max_pool2d(quantum[at][None], 3)[0]
        value, hit = _impulses(blocks, ok, threshold, 3 * sigma, q, mirror=False)
        if bool(hit.any()):
            y[at] = torch.where(up(hit), up(value / 9), y[at])
            hits[at] |= up(hit)
    return y, hits


def _impulses(y: torch.Tensor, v: torch.Tensor, threshold: float, sigma: float, quantum=None, mirror=True):
    """:func:`repair_impulses` on one channel ``y`` (1, H, W) float64 with noise level ``sigma``
    and quantization steps ``quantum`` (1, H, W) or None: the repaired values and the impulses.
    ``mirror``: judge the border by mirrored neighbours, else not at all."""
    from torchperiscope.analysis import NOISE_SAMPLES

    H, W = y.shape[-2:]
    # on the border the neighbours are mirrored (row -1 = row 1): 5 (3 in a corner) judge there
    mode = "reflect" if mirror else "constant"
    pad, pad_v = (torch.nn.functional.pad(t, (1, 1, 1, 1), mode=mode) for t in (y, v.double()))
    hi1, hi2 = torch.full_like(y, -math.inf), torch.full_like(y, -math.inf)  # the neighbours' 2 largest
    lo1, lo2 = torch.full_like(y, math.inf), torch.full_like(y, math.inf)  # and 2 smallest
    total, count, tmp = torch.zeros_like(y), torch.zeros_like(y), torch.empty_like(y)
    for i, j in [(i, j) for i in range(3) for j in range(3) if (i, j) != (1, 1)]:  # no 8-fold stack
        x = pad[:, i : i + H, j : j + W]
        torch.maximum(hi2, torch.minimum(hi1, x, out=tmp), out=hi2)
        torch.maximum(hi1, x, out=hi1)
        torch.minimum(lo2, torch.maximum(lo1, x, out=tmp), out=lo2)
        torch.minimum(lo1, x, out=lo1)
        total += x
        count += pad_v[:, i : i + H, j : j + W]
    level = ((total - hi1 - lo1) / 6).abs_()  # the neighbours' level without their extremes
    sample = torch.where(v, level, torch.nan).flatten()
    med = sample[:: max(1, sample.numel() // NOISE_SAMPLES)].nanmedian()  # a strided sample
    shot = (level / med.clamp_min(torch.finfo(torch.float64).tiny)).clamp_min_(1).sqrt_()
    noise = torch.maximum(sigma * shot, 1e-3 * level)
    if quantum is not None:
        noise = torch.maximum(noise, quantum)
    noise = noise.mul_(threshold)
    bright = (y - hi2) > torch.maximum(noise, SPREAD * (hi2 - lo1))  # beyond the 7 others
    dark = (lo2 - y) > torch.maximum(noise, SPREAD * (hi1 - lo2))
    hit = v & (count == 8) & (bright | dark)
    value = torch.where(bright, total - hi1, total - lo1).div_(7)  # the 7 others' mean
    return value, hit


def check_frame(photo: Photo, frame: Photo, name: str) -> None:
    """Raise :class:`PeriscopeError` naming ``name`` unless ``frame`` (an ambient or flat-field frame,
    loaded as the photo) has the photo's native size (before rectification and binning): the same
    camera and framing, so that the same ``corners`` and ``resolution`` apply to both. Warns when
    the two files are of different formats or encodings: their units may differ (a 16-bit TIFF's
    full scale against an array of raw counts), which no check can see."""
    (fh, fw), (ph, pw) = frame.meta["native_shape"], photo.meta["native_shape"]
    if (fh, fw) != (ph, pw):
        raise PeriscopeError(
            f"{name}: native size {fh} x {fw} differs from the photo's {ph} x {pw} ({photo.meta['path']}); "
            "expected a frame of the same camera and framing"
        )
    kinds = [tuple(p.meta.get(k) for k in ("format", "encoding")) for p in (frame, photo)]
    unknown = [p.meta["path"] for p in (photo, frame) if p.meta.get("exposure_time", 1) is None]
    if unknown:  # a RAW file without its exposure time: not normalized, so equal exposures assumed
        warnings.warn(
            f"{name}: no exposure time in {', '.join(map(str, unknown))}: photo and frame are taken "
            "as exposed alike (a frame at another exposure is then wrong by the ratio)",
            UserWarning,
            stacklevel=2,
        )
    if kinds[0] != kinds[1]:
        warnings.warn(
            f"{name}: a {'/'.join(map(str, kinds[0]))} file for a {'/'.join(map(str, kinds[1]))} photo: "
            "their units may differ (full scale against raw counts, another exposure), and the frame "
            "is used as it is; save both the same way",
            UserWarning,
            stacklevel=2,
        )


def subtract_ambient(photo: torch.Tensor, frame: torch.Tensor, name: str = "ambient frame"):
    """``photo - frame`` for a linear photo (..., C, H, W) and its *ambient frame* (the same camera,
    exposure and framing with the hidden scene dark), and the measured signal-to-background ratio
    ``mean(photo - frame) / mean(frame)``.

    The difference keeps the noise of both (its variance is the sum) but no ambient light, so the
    dark-room model applies (no free background beyond a constant). Raises :class:`PeriscopeError`
    naming ``name`` when the shapes differ or the frame holds as much light as the photo (the scene
    was not dark, or the two are swapped). Check loaded frames with :func:`check_frame` first.
    """
    check_shape(frame, list(photo.shape), name)
    check_finite(frame, name)
    p, f = float(photo.double().mean()), float(frame.double().mean())
    if not p - f > 0:
        raise PeriscopeError(
            f"{name}: as bright as the photo on average ({f:.4g} against {p:.4g}): the hidden scene "
            "was not dark, or photo and frame are swapped"
        )
    return photo - frame, (p - f) / max(f, 1e-300)


FLAT_MIN = 0.05  # flat-field pixels below this fraction of the frame's mean are invalid (dust, lens edge)


def flat_field(
    photo: torch.Tensor, flat: torch.Tensor, valid: torch.Tensor | None = None, name: str = "flat frame"
):
    """Divide a linear photo (C, H, W) by its camera's *flat-field frame*, the relative response of
    each pixel (lens vignetting, sensor non-uniformity).

    ``flat`` (C, H, W) is a photo of a uniform target (a light panel, or an evenly lit diffuser
    over the lens) through the same lens, aperture and focus, loaded like the photo (same
    ``corners`` and ``resolution``); each channel is normalised to mean 1 over the pixels that stay
    valid, so the photo keeps its units. Pixels whose flat is below ``FLAT_MIN`` of that mean are marked
    invalid. Average several flat exposures: the flat's noise multiplies the photo.

    Returns ``(corrected (C, H, W), valid (1, H, W), info)`` with ``info`` = the flat's gain range
    per channel (``min``, ``max``) and the fraction of pixels it invalidated. Raises
    :class:`PeriscopeError` naming ``name`` when the shapes differ or the frame holds no light.
    Check a loaded flat with :func:`check_frame` first.
    """
    check_shape(flat, list(photo.shape), name)
    check_finite(flat, name)
    v = torch.ones(1, *photo.shape[-2:], dtype=torch.bool, device=photo.device) if valid is None else valid
    check_shape(v, [1, *photo.shape[-2:]], "valid")
    f = flat.double()
    ok = v
    for _ in range(2):  # the mean over the pixels that stay valid
        mean = (f * ok).flatten(1).sum(1) / ok.sum().clamp_min(1)  # (C,)
        if not bool((mean > 0).all()):
            raise PeriscopeError(f"{name}: a channel holds no light (mean {mean.tolist()})")
        rel = f / mean[:, None, None]
        ok = v & (rel >= FLAT_MIN).all(0, keepdim=True)
    if not bool(ok.any()):
        raise PeriscopeError(f"{name}: no pixel at {FLAT_MIN:g} of the frame's mean or above")
    out = torch.where(ok, photo.double() / rel.clamp_min(FLAT_MIN), torch.zeros((), dtype=torch.float64))
    relv = rel[:, ok[0]]
    info = {
        "gain_min": relv.amin(1).tolist(),
        "gain_max": relv.amax(1).tolist(),
        "invalidated_fraction": float((v & ~ok).double().mean()),
    }
    return out.to(photo.dtype), ok, info
