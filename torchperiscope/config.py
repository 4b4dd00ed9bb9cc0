"""Typed run configuration: frozen dataclasses read from YAML, validated, with dotted overrides.

Every field has a default (the D11 experiment of the reference README), except the few marked
required; ``simulate`` and ``occluder.search`` are optional sections (``None`` when absent).
Unknown keys are rejected with the dotted key named and close matches suggested. Lengths are metres
in the world frame (x right, y depth: scene plane y = 0, wall y = ``wall.depth``, z up).

Input paths (``photo.path``, ``photo.ambient``, ``photo.flat``, ``photo.truth``, ``occluder.mesh``
when not a preset, ``simulate.scene`` when not ``builtin:NAME``) are resolved to absolute paths and
must exist: relative to the YAML file's folder when they come from a file, to the working directory
when they come from an override or a dict; ``~`` is expanded. ``output.dir`` is kept as written
(relative to the working directory), ``~`` expanded. A key may appear only once in a mapping.

Example:
    >>> cfg = Config.from_dict({"solver": {"lam": 0.02}})
    >>> cfg.solver.lam, cfg.wall.depth, cfg.simulate is None
    (0.02, 1.03, True)
    >>> apply_overrides({}, ["scene.resolution=[10, 12]"])
    {'scene': {'resolution': [10, 12]}}
"""

from __future__ import annotations

import contextlib
import copy
import dataclasses
import difflib
import math
import warnings
from collections.abc import Callable, Mapping, Sequence
from dataclasses import MISSING, dataclass, field
from pathlib import Path
from typing import Any

import torch
import yaml

from torchperiscope._checks import PeriscopeError, check_positive, check_range
from torchperiscope.localization import SEARCH_WIDTHS
from torchperiscope.occluders import PRESETS, from_name

__all__ = [
    "MESH_PRESETS",
    "SceneConfig",
    "WallConfig",
    "SearchBox",
    "OccluderConfig",
    "PhotoConfig",
    "ModelConfig",
    "SimulateConfig",
    "SolverConfig",
    "LocalizeConfig",
    "RefineConfig",
    "AnalysisConfig",
    "OutputConfig",
    "Config",
    "load_config",
    "apply_overrides",
]

MESH_PRESETS = tuple(PRESETS)
_BUILTIN = "builtin:"

Parser = Callable[[Any, str], Any]


# ---------------------------------------------------------------- value parsers: (value, dotted name)
def _number(v: Any, name: str) -> float:
    """A finite real; numeric strings are accepted (PyYAML reads ``1e-6`` as a string)."""
    if isinstance(v, bool) or not isinstance(v, int | float | str):
        raise PeriscopeError(f"{name}: expected a number, got {v!r}")
    try:
        x = float(v)
    except ValueError:
        raise PeriscopeError(f"{name}: expected a number, got {v!r}") from None
    if not math.isfinite(x):
        raise PeriscopeError(f"{name}: expected a finite number, got {v!r}")
    return x


def _positive(v: Any, name: str) -> float:
    return check_positive(_number(v, name), name)


def _nonneg(v: Any, name: str) -> float:
    return check_positive(_number(v, name), name, strict=False)


def _fraction(v: Any, name: str) -> float:
    x = _number(v, name)
    if not 0.0 < x <= 1.0:
        raise PeriscopeError(f"{name}: expected a number in (0, 1], got {v!r}")
    return x


def _integer(minimum: int) -> Parser:
    def parse(v: Any, name: str) -> int:
        if isinstance(v, bool) or not isinstance(v, int) or v < minimum:
            raise PeriscopeError(f"{name}: expected an integer >= {minimum}, got {v!r}")
        return v

    return parse


def _bool(v: Any, name: str) -> bool:
    if not isinstance(v, bool):
        raise PeriscopeError(f"{name}: expected true or false, got {v!r}")
    return v


def _string(v: Any, name: str) -> str:
    if not isinstance(v, str) or not v:
        raise PeriscopeError(f"{name}: expected a non-empty string, got {v!r}")
    return v


def _choice(*options: str) -> Parser:
    def parse(v: Any, name: str) -> str:
        if v not in options:
            raise PeriscopeError(f"{name}: expected one of {', '.join(options)}, got {v!r}")
        return v

    return parse


def _tuple(item: Parser, n: int | None, what: str) -> Parser:
    """A list of ``n`` items (``n=None``: one or more) parsed by ``item``, returned as a tuple."""

    def parse(v: Any, name: str) -> tuple:
        if not isinstance(v, list | tuple) or (len(v) != n if n is not None else not v):
            raise PeriscopeError(f"{name}: expected {what}, got {v!r}")
        return tuple(item(x, f"{name}[{i}]") for i, x in enumerate(v))

    return parse


def _optional(parse: Parser) -> Parser:
    return lambda v, name: None if v is None else parse(v, name)


def _range(v: Any, name: str) -> tuple[float, float]:
    if not isinstance(v, list | tuple) or len(v) != 2:
        raise PeriscopeError(f"{name}: expected a pair [lo, hi], got {v!r}")
    return check_range([_number(x, f"{name}[{i}]") for i, x in enumerate(v)], name)


def _spreads(v: Any, name: str) -> tuple[float, ...]:
    """A possibly empty list of positive distances (m)."""
    if not isinstance(v, list | tuple):
        raise PeriscopeError(f"{name}: expected a list of distances in metres (may be empty), got {v!r}")
    return tuple(_positive(x, f"{name}[{i}]") for i, x in enumerate(v))


_resolution = _tuple(_integer(1), 2, "[rows, columns] (positive integers)")
_wall_resolution = _tuple(
    _integer(3), 2, "[rows, columns] (integers >= 3: the wall needs 3 x 3 neighbourhoods)"
)
_resolutions = _tuple(_resolution, None, "a list of [rows, columns], one per width")
_wall_resolutions = _tuple(_wall_resolution, None, "a list of [rows, columns], one per width")


def _photo_resolution(v: Any, name: str) -> tuple[int, int]:
    """A wall resolution with the 25 3 x 3 neighbourhoods the photo's noise estimate needs."""
    rows, cols = _wall_resolution(v, name)
    if (rows - 2) * (cols - 2) < 25:
        raise PeriscopeError(
            f"{name}: expected (rows - 2) x (columns - 2) >= 25 (the noise estimate needs 25 3 x 3 "
            f"neighbourhoods, e.g. [7, 7]), got {list(v)}"
        )
    return rows, cols


def _resolution_or_list(one: Parser, many: Parser) -> Parser:
    """One [rows, columns] pair (shared by every width) or a list of pairs, one per width."""

    def parse(v: Any, name: str):
        if isinstance(v, list | tuple) and v and all(isinstance(x, list | tuple) for x in v):
            return many(v, name)
        return one(v, name)

    return parse


_vec3 = _tuple(_number, 3, "[x, y, z]")
_matrix3 = _tuple(_tuple(_number, 3, "a row of 3 numbers"), 3, "a 3 x 3 matrix (3 rows of 3 numbers)")


def _existing_file(v: Any, name: str, what: str) -> str:
    p = Path(_string(v, name)).expanduser()
    p = p if p.is_absolute() else Path.cwd() / p
    if not p.is_file():
        found = "is a directory, not a file" if p.is_dir() else "not found"
        raise PeriscopeError(f"{name}: {what} {p} {found}")
    return str(p)


def _mesh(v: Any, name: str) -> str:
    if v in MESH_PRESETS:
        return v
    return _existing_file(v, name, f"expected a preset ({', '.join(MESH_PRESETS)}) or a mesh file; file")


def _scene_source(v: Any, name: str) -> str:
    s = _string(v, name)
    if s.startswith(_BUILTIN):
        if len(s) == len(_BUILTIN):
            raise PeriscopeError(f"{name}: expected 'builtin:NAME' with a name, got {s!r}")
        return s
    return _existing_file(s, name, "scene image")


def _photo_path(v: Any, name: str) -> str:
    what = {"photo.ambient": "ambient frame", "photo.flat": "flat-field frame"}.get(name, "photo")
    return _existing_file(v, name, what)


def _truth_path(v: Any, name: str) -> str:
    return _existing_file(v, name, "ground-truth image")


def _folder(v: Any, name: str) -> str:
    return str(Path(_string(v, name)).expanduser())


# ---------------------------------------------------------------- field declarations
def _value(default: Any, parse: Parser) -> Any:
    return field(default=default, metadata={"parse": parse})


def _required(parse: Parser) -> Any:
    return field(metadata={"parse": parse})


def _section(cls: type, *, optional: bool = False) -> Any:
    def parse(v: Any, name: str) -> Any:
        return None if optional and v is None else _parse_section(cls, v, name)

    meta = {"parse": parse, "section": cls, "optional": optional}
    return field(default=None, metadata=meta) if optional else field(default_factory=cls, metadata=meta)


def _parse_section(cls: type, data: Any, name: str) -> Any:
    if data is None:
        data = {}
    if not isinstance(data, Mapping):
        raise PeriscopeError(f"{name or 'config'}: expected a mapping, got {data!r}")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    for key in data:
        if key not in fields:
            raise _unknown_key(str(key), fields, name)
    kwargs = {}
    for f in fields.values():
        dotted = f"{name}.{f.name}" if name else f.name
        if f.name in data:
            kwargs[f.name] = f.metadata["parse"](data[f.name], dotted)
        elif f.default is MISSING and f.default_factory is MISSING:
            raise PeriscopeError(f"{dotted}: missing (required)")
    obj = cls(**kwargs)
    obj._validate(name)
    return obj


def _unknown_key(key: str, fields: Mapping[str, Any], prefix: str) -> PeriscopeError:
    dotted = f"{prefix}.{key}" if prefix else key
    close = difflib.get_close_matches(key, list(fields), n=3, cutoff=0.6)
    if close:
        hint = "did you mean " + " or ".join(f"{prefix}.{c}" if prefix else c for c in close) + "?"
    else:
        hint = "expected one of " + ", ".join(fields)
    return PeriscopeError(f"{dotted}: unknown key; {hint}")


class _Section:
    """Mixin: cross-field checks after parsing (``_validate``) and plain-dict export."""

    def _validate(self, name: str) -> None:
        """Checks that involve more than one field (none by default)."""

    def to_dict(self) -> dict[str, Any]:
        """Plain dict of lists, numbers, strings and None (tuples become lists)."""
        return _plain(self)


def _plain(v: Any) -> Any:
    if dataclasses.is_dataclass(v):
        return {f.name: _plain(getattr(v, f.name)) for f in dataclasses.fields(v)}
    if isinstance(v, tuple | list):
        return [_plain(x) for x in v]
    return v


# ---------------------------------------------------------------- sections
@dataclass(frozen=True)
class SceneConfig(_Section):
    """The hidden scene plane y = 0: extent (m) and recovered image size (rows, columns)."""

    x: tuple[float, float] = _value((0.021, 0.429), _range)
    z: tuple[float, float] = _value((0.136, 0.4445), _range)
    resolution: tuple[int, int] = _value((29, 36), _resolution)


@dataclass(frozen=True)
class WallConfig(_Section):
    """The wall plane y = depth (m) and the camera's field of view on it (m)."""

    depth: float = _value(1.03, _positive)
    x: tuple[float, float] = _value((0.521, 0.9582), _range)
    z: tuple[float, float] = _value((0.048, 0.4852), _range)


@dataclass(frozen=True)
class SearchBox(_Section):
    """Box (m) in which the occluder's reference point is localized; all three ranges required."""

    x: tuple[float, float] = _required(_range)
    y: tuple[float, float] = _required(_range)
    z: tuple[float, float] = _required(_range)


@dataclass(frozen=True)
class OccluderConfig(_Section):
    """Occluder mesh (preset or file), preset size (m), pose (m, axis-angle radians), search box."""

    mesh: str = _value("card_with_bar", _mesh)
    size: float = _value(0.075, _positive)
    position: tuple[float, float, float] = _value((0.475, 0.570, 0.214), _vec3)
    rotation: tuple[float, float, float] | None = _value(None, _optional(_vec3))
    search: SearchBox | None = _section(SearchBox, optional=True)


@dataclass(frozen=True)
class PhotoConfig(_Section):
    """Photo input (see :func:`torchperiscope.camera.load_photo`); ``path`` None when simulating.
    ``ambient``: an optional ambient frame -- the same camera, exposure and framing with the hidden
    scene dark -- loaded like the photo and subtracted from it (a measured ambient field instead of
    a fitted one; then the dark-room settings apply, configs/ambient_frame.yaml). ``ambient_drift``:
    when the frame's light may differ from the photo's by a factor per channel (lamps that dim or
    brighten, exposure), that factor is profiled out of the
    refinement's score by errors-in-variables regression (``frame=`` of
    :func:`torchperiscope.localization.refine`; the search scores the plain difference) and the
    photo minus that factor times the frame is reconstructed (true); false (the default) only
    subtracts the frame (experiments/ambient_localization.py --drift). ``ambient_exposures``: the
    ambient frame is the mean of this many exposures (its noise variance 1 / n of the photo's, the
    regression's ``frame_noise``; a simulated frame is made so). ``flat``: an optional flat-field frame
    of the camera (the same lens, aperture and focus, of a uniform target), loaded like the photo;
    the photo (after the ambient frame) is divided by it (:func:`torchperiscope.camera.flat_field`).
    Lens vignetting of a few per cent otherwise moves the dark-room estimate by centimetres
    (experiments/mismatch.py). ``truth``: an optional image of what the hidden scene showed (8-bit
    files sRGB-decoded; a ``.mat`` file's ``ground_truth`` variable when it has one, as the published
    data files do), for the metrics of a measured photo; its units are unknown, so it is first
    scaled per channel to the photo's through the model at the refined pose
    (:func:`torchperiscope.solvers.fit_scale`). ``impulses``: isolated pixels beyond all but one of
    their 8 neighbours by more than this many noise levels (hot or dead sensor sites, a render's fireflies)
    are replaced by their neighbours' mean before binning (:func:`torchperiscope.camera.repair_impulses`;
    null: off)."""

    path: str | None = _value(None, _optional(_photo_path))
    ambient: str | None = _value(None, _optional(_photo_path))
    flat: str | None = _value(None, _optional(_photo_path))
    truth: str | None = _value(None, _optional(_truth_path))
    ambient_drift: bool = _value(False, _bool)
    ambient_exposures: int = _value(1, _integer(1))
    resolution: tuple[int, int] = _value((126, 126), _photo_resolution)
    corners: tuple[tuple[float, float], ...] | None = _value(
        None, _optional(_tuple(_tuple(_number, 2, "[x, y]"), 4, "4 pixel positions [x, y] (TL, TR, BR, BL)"))
    )
    white_balance: tuple[float, float, float] | None = _value(
        None, _optional(_tuple(_positive, 3, "3 gains [r, g, b]"))
    )
    camera_matrix: tuple[tuple[float, float, float], ...] | None = _value(None, _optional(_matrix3))
    saturation: float = _value(0.98, _fraction)
    impulses: float | None = _value(8.0, _optional(_positive))


@dataclass(frozen=True)
class ModelConfig(_Section):
    """Forward model: q x q sources per scene patch, cos^p emitter [horizontal, vertical], mask."""

    quadrature: int = _value(4, _integer(1))
    emitter: tuple[float, float] = _value((0.0, 0.0), _tuple(_nonneg, 2, "[horizontal, vertical] exponents"))
    visibility: str = _value("hard", _choice("hard", "soft"))
    soft_width: float = _value(1.0, _positive)
    dtype: str = _value("float32", _choice("float32", "float64"))
    device: str = _value("cpu", _choice("cpu", "cuda", "auto"))

    @property
    def torch_dtype(self) -> torch.dtype:
        """``torch.float32`` or ``torch.float64``."""
        return getattr(torch, self.dtype)

    def torch_device(self) -> torch.device:
        """The device to compute on; ``auto`` picks CUDA when available."""
        cuda = torch.cuda.is_available()
        if self.device == "cuda" and not cuda:
            raise PeriscopeError("model.device: cuda requested but torch.cuda.is_available() is False")
        return torch.device("cuda" if self.device == "cuda" or (self.device == "auto" and cuda) else "cpu")


@dataclass(frozen=True)
class SimulateConfig(_Section):
    """Synthetic photo: scene source, grids, noise (``snr_db`` None = noiseless), true pose;
    ``ambient_frame``: also simulate an ambient frame (``sbr``'s light alone, its own noise) and
    subtract it from the photo, as ``photo.ambient`` does for a measured one; ``frame_drift``: the
    frame's lamps that fraction dimmer than the photo's (lights that drift); ``lamp_shadows``: the
    occluder shadows the ambient lamps farther from the wall than it; ``lamp_distance`` and
    ``lamp_height``: the lamps' distances from the wall and heights above the field of view's lower
    edge, [lo, hi] in wall widths (farther: smoother light); ``vignetting``: the camera's distance
    from the wall (m) for its natural cos^4 vignetting (null: none;
    :func:`torchperiscope.simulate.vignetting`); ``flat_frame``: also simulate the camera's
    flat-field frame and divide the photo by it, as ``photo.flat`` does for a measured one."""

    scene: str = _required(_scene_source)
    resolution: tuple[int, int] = _value((100, 100), _resolution)
    photo_resolution: tuple[int, int] = _value((1008, 1008), _wall_resolution)
    quadrature: int = _value(8, _integer(1))
    snr_db: float | None = _value(45.0, _optional(_number))
    sbr: float | None = _value(None, _optional(_positive))
    poisson_peak: float | None = _value(None, _optional(_positive))
    emitter: tuple[float, float] | None = _value(
        None, _optional(_tuple(_nonneg, 2, "[horizontal, vertical] exponents"))
    )
    position: tuple[float, float, float] | None = _value(None, _optional(_vec3))
    seed: int = _value(0, _integer(0))
    ambient_frame: bool = _value(False, _bool)
    frame_drift: float = _value(0.0, _number)
    lamp_shadows: bool = _value(True, _bool)
    lamp_distance: tuple[float, float] = _value((0.3, 1.5), _range)
    lamp_height: tuple[float, float] = _value((-1.0, 2.0), _range)
    vignetting: float | None = _value(None, _optional(_positive))
    flat_frame: bool = _value(False, _bool)


@dataclass(frozen=True)
class SolverConfig(_Section):
    """TV-FISTA: weight, iteration cap, relative tolerance, options, optional upper bound, and the
    ambient-light model (``background``: degree of a smooth wall polynomial that is a free nuisance,
    as in ``localize``; 0 = a constant, which differencing cancels anyway; 2 for lit rooms)."""

    lam: float = _value(1e-3, _nonneg)
    iterations: int = _value(200, _integer(1))
    tol: float = _value(1.0e-5, _nonneg)
    monotone: bool = _value(False, _bool)
    differencing: bool = _value(True, _bool)
    upper_bound: float | None = _value(None, _optional(_positive))
    background: int | None = _value(0, _optional(_integer(0)))


_SCORE_METHODS = ("evidence", "profile", "projection")  # torchperiscope.localization's scores


@dataclass(frozen=True)
class LocalizeConfig(_Section):
    """Occluder localization (eq. 10, :func:`torchperiscope.localization.localize`): the first grid
    over ``occluder.search``, one annealed stage per soft width (model wall pixels) on the cheap
    ``scene_resolution`` x ``wall_resolution`` model (one pair, or a list with one per width),
    sources per patch, the score ``method``, the ambient-light model (``background``: degree of the
    wall polynomial projected out; 0 = a constant, 2 for rooms with ambient light), ``blur``: null
    or one sd per width (model wall pixels) of a Gaussian blur of the photo and the model alike
    (instead of a wide soft width, which blurs the model only), ``moves``: how many times a later
    stage may re-centre its grid on a best point at the grid's face (0: never), ``beam``: how many
    of the first grid's best local maxima the later stages follow (the best last-stage score
    wins; 1: the best grid point only), ``rank`` for
    ``method: projection``; ``gain``: degree of a free smooth wall gain multiplying the scene's
    light (lens vignetting, uneven wall albedo; null: the photometry is trusted), used by the
    search, the refinement and the scene recovery. A photo that is not flat-fielded
    (``photo.flat``) needs it: a few per cent of vignetting otherwise moves the estimate by
    centimetres, at the price of a coarser estimate when the photometry is right
    (experiments/mismatch.py; needs ``method`` evidence or profile). ``gain_fallback`` (a degree,
    with ``gain`` null): trust the photometry, and when the run's gain test rejects it at the
    estimate with a gain of more than 3 %, run again with that gain (:func:`torchperiscope.pipeline.run`).
    ``emitter_fit``: null, or the emitter profiles ``[horizontal, vertical]`` (cos exponents, as
    ``model.emitter``) to choose from, for a monitor whose angular profile is unknown: the search
    runs once per profile (and ``model.emitter``), and the run models the scene with the profile
    whose search scores best (with a known pose: scored there); needs ``method`` evidence or
    profile."""

    grid: tuple[int, int, int] = _value((7, 7, 7), _tuple(_integer(1), 3, "[nx, ny, nz] (positive integers)"))
    widths: tuple[float, ...] = _value(SEARCH_WIDTHS, _tuple(_positive, None, "a non-empty list of widths"))
    blur: tuple[float, ...] | None = _value(None, _optional(_tuple(_nonneg, None, "a list of blur sds")))
    moves: int = _value(2, _integer(0))
    beam: int = _value(1, _integer(1))
    scene_resolution: tuple = _value((16, 16), _resolution_or_list(_resolution, _resolutions))
    wall_resolution: tuple = _value((32, 32), _resolution_or_list(_wall_resolution, _wall_resolutions))
    quadrature: int = _value(2, _integer(1))
    method: str = _value("evidence", _choice(*_SCORE_METHODS))
    background: int | None = _value(0, _optional(_integer(0)))
    rank: int = _value(10, _integer(1))
    gain: int | None = _value(None, _optional(_integer(1)))
    gain_fallback: int | None = _value(None, _optional(_integer(1)))
    emitter_fit: tuple[tuple[float, float], ...] | None = _value(
        None,
        _optional(_tuple(_tuple(_nonneg, 2, "[horizontal, vertical] exponents"), None, "a list of emitters")),
    )

    def _validate(self, name: str) -> None:
        n = len(self.widths)
        if self.gain is not None and self.gain_fallback is not None:
            raise PeriscopeError(
                f"{name}.gain_fallback: needs {name}.gain null (the fallback localizes again with a "
                "gain when the trusted photometry fails its test)"
            )
        if self.blur is not None and len(self.blur) != n:
            raise PeriscopeError(f"{name}.blur: expected one sd per width ({n}), got {len(self.blur)}")
        for key in ("scene_resolution", "wall_resolution"):
            v = getattr(self, key)
            if isinstance(v[0], tuple) and len(v) != n:
                raise PeriscopeError(
                    f"{name}.{key}: expected one [rows, columns] or one per width ({n}), got {len(v)}"
                )


@dataclass(frozen=True)
class RefineConfig(_Section):
    """Joint pose refinement (:func:`torchperiscope.localization.refine`): L-BFGS on the same score
    through the soft visibility, one stage per soft width (model wall pixels, annealed), each with
    its model resolutions and iteration cap. ``spread`` (m): extra starts at +-s along x, y, z
    around the estimate, the best-scoring end kept ([]: the estimate only). ``max_step`` (m): how
    far one width may move a start. ``method`` and ``background``: the refinement's own score and
    ambient model (null: those of ``localize``). ``hops``: how many times the kept end may move to
    a lattice neighbour (one scene patch's shift) that scores higher (0: never)."""

    enabled: bool = _value(True, _bool)
    widths: tuple[float, ...] = _value((0.5, 0.25), _tuple(_positive, None, "a non-empty list of widths"))
    scene_resolutions: tuple[tuple[int, int], ...] = _value(((24, 24), (32, 32)), _resolutions)
    wall_resolutions: tuple[tuple[int, int], ...] = _value(((42, 42), (63, 63)), _wall_resolutions)
    iterations: tuple[int, ...] = _value(
        (8, 8), _tuple(_integer(1), None, "a list of iteration caps, one per width")
    )
    spread: tuple[float, ...] = _value((), _spreads)
    max_step: float = _value(0.01, _positive)
    method: str | None = _value(None, _optional(_choice(*_SCORE_METHODS)))
    background: int | None = _value(None, _optional(_integer(0)))
    hops: int = _value(0, _integer(0))

    def _validate(self, name: str) -> None:
        n = len(self.widths)
        for key in ("scene_resolutions", "wall_resolutions", "iterations"):
            if len(getattr(self, key)) != n:
                got = len(getattr(self, key))
                raise PeriscopeError(f"{name}.{key}: expected one entry per width ({n}), got {got}")


@dataclass(frozen=True)
class AnalysisConfig(_Section):
    """Computable field of view, Cramér–Rao bound of the scene (grid size, noise standard
    deviation) and of the estimated occluder pose (``pose_crb``: its noise is estimated from the
    photo); ``pose_check``: a known pose (no ``occluder.search``) checked against the photo (a few
    refinement iterations from it; warned where it is off)."""

    cfov: bool = _value(True, _bool)
    crb: bool = _value(False, _bool)
    crb_resolution: tuple[int, int] = _value((10, 10), _resolution)
    noise_sigma: float = _value(1.0, _positive)
    pose_crb: bool = _value(True, _bool)
    pose_check: bool = _value(True, _bool)


@dataclass(frozen=True)
class OutputConfig(_Section):
    """Run folder (relative to the working directory unless absolute; ``~`` expanded)."""

    dir: str = _value("runs/default", _folder)


@dataclass(frozen=True)
class Config(_Section):
    """The whole run configuration; see the module docstring for path and default rules."""

    scene: SceneConfig = _section(SceneConfig)
    wall: WallConfig = _section(WallConfig)
    occluder: OccluderConfig = _section(OccluderConfig)
    photo: PhotoConfig = _section(PhotoConfig)
    model: ModelConfig = _section(ModelConfig)
    simulate: SimulateConfig | None = _section(SimulateConfig, optional=True)
    solver: SolverConfig = _section(SolverConfig)
    localize: LocalizeConfig = _section(LocalizeConfig)
    refine: RefineConfig = _section(RefineConfig)
    analysis: AnalysisConfig = _section(AnalysisConfig)
    output: OutputConfig = _section(OutputConfig)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any] | None) -> Config:
        """Parse and validate a nested dict (as read from YAML); relative paths against the cwd."""
        return _parse_section(cls, data, "")

    def dump_yaml(self) -> str:
        """YAML text that :func:`load_config` reads back to an equal config."""
        return yaml.dump(self.to_dict(), Dumper=_Dumper, sort_keys=False)

    def _occluder_depths(self) -> tuple[float, float]:
        """The occluder's vertices' y relative to its reference point (min, max), with the
        configured rotation (a mesh file's vertices are placed by the file, its origin the
        reference); warns when the occluder is larger than the room is deep (a mesh file in
        millimetres is read as metres)."""
        occ = from_name(self.occluder.mesh, self.occluder.size)
        rot = list(self.occluder.rotation) if self.occluder.rotation else []
        V = occ.vertices(torch.tensor([[0.0, 0.0, 0.0, *rot]], dtype=torch.float64))
        V = V[occ.valid[None].expand(V.shape[:-1])]  # (n, 3), the legs' floor vertices as posed at 0
        span = float((V.amax(0) - V.amin(0))[[0, 2]].max())
        if span > self.wall.depth:
            warnings.warn(
                f"occluder.mesh: the occluder spans {span:.3g} m, more than the scene-to-wall depth "
                f"{self.wall.depth} m: is the mesh in millimetres? (mesh files are read in metres)",
                UserWarning,
                stacklevel=2,
            )
        return float(V[:, 1].min()), float(V[:, 1].max())

    def _validate(self, name: str) -> None:
        depth = self.wall.depth
        if self.localize.gain is not None or self.localize.gain_fallback is not None:
            for key, method in (("localize", self.localize.method), ("refine", self.refine.method)):
                if method == "projection":
                    raise PeriscopeError(
                        f"{key}.method: projection has no scene fit to carry localize.gain; use "
                        "evidence or profile"
                    )
        methods = (self.localize.method, self.refine.method or self.localize.method)  # searches, check
        if self.localize.emitter_fit is not None and "projection" in methods:
            raise PeriscopeError(
                "localize.emitter_fit: the profiles are compared by their log-likelihood, which the "
                "projection score is not; use evidence or profile (refine.method, localize.method)"
            )

        lo_y, hi_y = self._occluder_depths()

        def inside(y: float, what: str) -> None:  # y: the reference point's; the vertices' range
            if not (0.0 < y + lo_y and y + hi_y < depth):
                span = f" puts its vertices at y in [{y + lo_y:.4g}, {y + hi_y:.4g}], which"
                span = "" if lo_y == hi_y == 0 else span
                raise PeriscopeError(
                    f"{what}: y = {y}{span} must lie strictly between the scene plane (0) and the wall "
                    f"(wall.depth = {depth})"
                )

        inside(self.occluder.position[1], "occluder.position")
        if self.occluder.search is not None:
            lo, hi = self.occluder.search.y
            inside(lo, "occluder.search.y")
            inside(hi, "occluder.search.y")
        sim = self.simulate
        if sim is not None and sim.ambient_frame and sim.sbr is None:
            raise PeriscopeError("simulate.ambient_frame: needs ambient light to measure (simulate.sbr)")
        if sim is not None:
            if sim.position is not None:
                inside(sim.position[1], "simulate.position")
            if any(p < r for p, r in zip(sim.photo_resolution, self.photo.resolution, strict=True)):
                need, got = list(self.photo.resolution), list(sim.photo_resolution)
                raise PeriscopeError(
                    f"simulate.photo_resolution: expected at least photo.resolution {need} (binning "
                    f"cannot upsample), got {got}"
                )


class _Dumper(yaml.SafeDumper):
    """Block-style mappings, flow-style lists (``x: [0.021, 0.429]``)."""


_Dumper.add_representer(list, lambda d, v: d.represent_sequence("tag:yaml.org,2002:seq", v, flow_style=True))


# ---------------------------------------------------------------- loading and overrides
_INPUT_PATHS = (
    ("photo", "path"),
    ("photo", "ambient"),
    ("photo", "flat"),
    ("photo", "truth"),
    ("occluder", "mesh"),
    ("simulate", "scene"),
)


def _resolve_input_paths(data: dict[str, Any], base: Path) -> None:
    """Make relative input paths in a raw dict absolute against ``base`` (in place)."""
    for section, key in _INPUT_PATHS:
        sec = data.get(section)
        value = sec.get(key) if isinstance(sec, dict) else None
        if not isinstance(value, str) or value in MESH_PRESETS or value.startswith(_BUILTIN):
            continue
        p = Path(value).expanduser()
        if not p.is_absolute():
            sec[key] = str(base / p)


class _Loader(yaml.SafeLoader):
    """``yaml.SafeLoader`` that refuses duplicate keys (PyYAML silently keeps the last one)."""

    where = "YAML"

    def construct_mapping(self, node: yaml.MappingNode, deep: bool = False) -> dict[Any, Any]:
        lines: dict[Any, int] = {}
        for key_node, _ in node.value:
            if key_node.tag == "tag:yaml.org,2002:merge":  # `<<: *base` may be overridden
                continue
            key, line = self.construct_object(key_node, deep=True), key_node.start_mark.line + 1
            with contextlib.suppress(TypeError):  # an unhashable key: PyYAML reports it
                if key in lines:
                    raise PeriscopeError(
                        f"{self.where}: line {line}: duplicate key {key!r} (first on line "
                        f"{lines[key]}); each key may appear once in a mapping"
                    )
                lines[key] = line
        return super().construct_mapping(node, deep)


def _load_yaml(text: str, where: str) -> Any:
    """``yaml.safe_load`` refusing duplicate keys; ``where`` names the text in the error."""
    loader = _Loader(text)
    loader.where = where
    try:
        return loader.get_single_data()
    finally:
        loader.dispose()


def apply_overrides(data: Mapping[str, Any], overrides: Sequence[str]) -> dict[str, Any]:
    """Return a copy of ``data`` with ``KEY=VALUE`` items set (VALUE read as YAML).

    Keys are dotted paths checked against the schema (``solver.lam=0.02``); a missing section is
    created (``simulate.scene=builtin:x``); a mapping for a section is merged into it
    (``occluder={size: 0.06}`` keeps the mesh); ``simulate=null`` removes an optional section
    (null for any other section is refused).
    """
    out = copy.deepcopy(dict(data))
    for item in overrides:
        key, sep, text = item.partition("=")
        key = key.strip()
        if not sep or not key:
            raise PeriscopeError(f"--set: expected KEY=VALUE, got {item!r}")
        try:
            value = _load_yaml(text, f"--set {key}")
        except yaml.YAMLError:
            raise PeriscopeError(f"--set {key}: cannot read value {text!r} as YAML") from None
        _set_dotted(out, key, value)
    return out


def _set_dotted(data: dict[str, Any], key: str, value: Any) -> None:
    parts = key.split(".")
    cls: type = Config
    node = data
    for i, part in enumerate(parts):
        fields = {f.name: f for f in dataclasses.fields(cls)}
        prefix = ".".join(parts[:i])
        if part not in fields:
            raise _unknown_key(part, fields, prefix)
        sub = fields[part].metadata.get("section")
        if i == len(parts) - 1:
            if sub is not None and value is None and not fields[part].metadata["optional"]:
                raise PeriscopeError(f"{key}: a section, cannot be null (set its keys instead)")
            if sub is None or not isinstance(value, Mapping):
                node[part] = value
                return
            if not isinstance(node.get(part), dict):
                node[part] = {}
            for k, v in value.items():
                _set_dotted(data, f"{key}.{k}", v)
            return
        if sub is None:
            raise PeriscopeError(f"{key}: {'.'.join(parts[: i + 1])} is a value, not a section")
        if not isinstance(node.get(part), dict):
            node[part] = {}
        node, cls = node[part], sub


def load_config(path: str | Path, overrides: Sequence[str] = ()) -> Config:
    """Read a YAML config, apply dotted overrides, validate; raises PeriscopeError naming the field."""
    path = Path(path)
    if not path.is_file():
        raise PeriscopeError(f"{path}: no such config file")
    try:
        data = _load_yaml(path.read_text(encoding="utf-8"), str(path))
    except UnicodeDecodeError as e:
        raise PeriscopeError(
            f"{path}: not UTF-8 text ({e.reason} at byte {e.start}); save it as UTF-8"
        ) from None
    except yaml.YAMLError as e:
        raise PeriscopeError(f"{path}: not valid YAML ({' '.join(str(e).split())})") from None
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise PeriscopeError(
            f"{path}: expected a mapping of sections at the top level, got {type(data).__name__}"
        )
    _resolve_input_paths(data, path.resolve().parent)
    return Config.from_dict(apply_overrides(data, overrides))
