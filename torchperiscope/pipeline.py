"""The main job: a photograph (loaded or simulated) in, a report out.

Stages, run by :class:`~torchperiscope.runner.Runner` in a resumable run folder::

    photo -> localize -> reconstruct -> refine -> evaluate -> report

* ``photo``: :func:`~torchperiscope.camera.load_photo`, or :func:`~torchperiscope.simulate.simulate_photo`
  when the config has a ``simulate`` section (a finer model than the inversion); minus the ambient
  frame (``photo.ambient`` or ``simulate.ambient_frame``, :func:`~torchperiscope.camera.subtract_ambient`)
  when there is one, then divided by the flat-field frame (``photo.flat`` or
  ``simulate.flat_frame``, :func:`~torchperiscope.camera.flat_field`) when there is one.
* ``localize``: subspace-projection search inside ``occluder.search`` (skipped without one: the
  configured ``occluder.position`` is taken as known).
* ``reconstruct``: TV-FISTA on the differenced photo (eq. 11) at the occluder estimate.
* ``refine``: joint occluder/scene refinement through the soft visibility (when searching).
* ``evaluate``: least-squares and Tikhonov baselines, metrics against the ground truth when known,
  CFOV, optional Cramér–Rao map.
* ``report``: ``scene.npy`` / ``scene.png`` and figures; ``result.json`` holds
  ``occluder_position`` (m, the mesh reference point), ``scene_path`` (float32 (C, h, w), row 0 =
  largest z, column 0 = largest x), ``timings`` (s per stage) and ``metrics``.
"""

from __future__ import annotations

import functools
import hashlib
import math
import shutil
import statistics
import sys
import time
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ._checks import PeriscopeError
from .camera import check_frame, flat_field, load_photo, subtract_ambient
from .config import Config
from .geometry import Geometry, ScenePlane, Wall
from .runner import json_ready, progress, progress_enabled

__all__ = [
    "run",
    "reconstruct",
    "simulate",
    "simulate_from_config",
    "crb",
    "build_geometry",
    "build_occluder",
    "pose_tensor",
    "load_scene_image",
    "search_box",
    "localize_options",
    "refine_options",
    "with_gain",
]


# reports pick the best of these against the truth: 10^-6 .. 10^2 in half decades (one Gram and one
# eigendecomposition serve the whole grid, so each value costs two N x N products)
TIKHONOV_GRID = [10.0 ** (e / 2) for e in range(-12, 5)]


# ---------------------------------------------------------------------------------------- building
def build_geometry(cfg: Config, scene=None, wall=None) -> Geometry:
    """The config's geometry, at the working resolutions unless ``scene`` / ``wall`` (rows, cols) given."""
    return Geometry(
        ScenePlane(cfg.scene.x, cfg.scene.z, scene or cfg.scene.resolution),
        Wall(cfg.wall.depth, cfg.wall.x, cfg.wall.z, wall or cfg.photo.resolution),
    )


def build_occluder(cfg: Config):
    from .occluders import from_name

    return from_name(cfg.occluder.mesh, cfg.occluder.size)


def pose_tensor(cfg: Config, position, dtype=torch.float64) -> torch.Tensor:
    """(1, 3) translation, or (1, 6) with the configured axis-angle rotation."""
    p = list(map(float, position)) + (list(cfg.occluder.rotation) if cfg.occluder.rotation else [])
    return torch.tensor([p], dtype=dtype)


def search_box(cfg: Config) -> dict:
    """``occluder.search`` as the ``{"x": (lo, hi), "y": ..., "z": ...}`` box of
    :func:`~torchperiscope.localization.localize` (metres)."""
    box = cfg.occluder.search
    if box is None:
        raise PeriscopeError("occluder.search: the config has no search box")
    return {"x": box.x, "y": box.y, "z": box.z}


def _score_options(cfg: Config) -> dict:
    L = cfg.localize
    return dict(
        quadrature=L.quadrature,
        method=L.method,
        background=L.background,
        gain=L.gain,
        emitter=cfg.model.emitter,
    )


def localize_options(cfg: Config) -> dict:
    """Keyword arguments of :func:`~torchperiscope.localization.localize` from ``cfg.localize``,
    the model's emitter and the occluder's fixed rotation (the one place that maps them)."""
    L = cfg.localize
    return dict(
        grid=L.grid,
        widths=L.widths,
        blur=L.blur,
        moves=L.moves,
        beam=L.beam,
        scene_resolution=L.scene_resolution,
        wall_resolution=L.wall_resolution,
        rank=L.rank,
        rotation=cfg.occluder.rotation,
        **_score_options(cfg),
    )


def refine_options(cfg: Config) -> dict:
    """Keyword arguments of :func:`~torchperiscope.localization.refine` from ``cfg.refine`` (the
    schedule) and the scoring options of ``cfg.localize`` (the same score as the search unless
    ``refine.method`` / ``refine.background`` say otherwise)."""
    R = cfg.refine
    score = _score_options(cfg)
    for key in ("method", "background"):
        if getattr(R, key) is not None:
            score[key] = getattr(R, key)
    return dict(
        widths=R.widths,
        model_scene=R.scene_resolutions,
        model_wall=R.wall_resolutions,
        iterations=list(R.iterations),
        spread=R.spread,
        max_step=R.max_step,
        hops=R.hops,
        **score,
    )


def load_scene_image(source: str, resolution) -> torch.Tensor:
    """A ground-truth scene (3, h, w), linear, in the scene convention (as seen from the wall):
    ``builtin:NAME`` or an image file (8-bit images are sRGB-decoded; of a ``.mat`` file its
    ``ground_truth``, else its one numeric array unless that is a photo's ``image``),
    area-resampled."""
    from .geometry import area_resample
    from .simulate import builtin_scene

    if source.startswith("builtin:"):
        return builtin_scene(source.split(":", 1)[1], resolution)
    # of a .mat: its ground_truth, else its one array (a file holding just the truth, any name)
    named = ("ground_truth",) if Path(source).suffix.lower() == ".mat" else None
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the 8-bit warning is about photos of the wall, not scenes
        p = load_photo(source, dtype=torch.float64, variable=named, mosaic=False, impulses=None)  # 2-D: grey
    if p.meta.get("format") == "mat" and p.meta.get("variable") == "image":
        raise PeriscopeError(
            f"{source}: has no 'ground_truth', and its 'image' is a photo of the wall, not the hidden scene"
        )
    return area_resample(p.image[None], resolution)[0]


def _transport_kw(cfg: Config) -> dict:
    return dict(quadrature=cfg.model.quadrature, emitter=cfg.model.emitter)


def _device_dtype(cfg: Config):
    return cfg.model.torch_device(), cfg.model.torch_dtype


# ------------------------------------------------------------------------------------------ stages
def _load(cfg: Config, path: str):
    """``path`` through :func:`~torchperiscope.camera.load_photo` with the config's photo settings
    (it warns, naming the file, about what it met)."""
    return load_photo(
        path,
        resolution=cfg.photo.resolution,
        corners=cfg.photo.corners,
        white_balance=cfg.photo.white_balance,
        camera_matrix=cfg.photo.camera_matrix,
        saturation=cfg.photo.saturation,
        impulses=cfg.photo.impulses,
        fov_aspect=(cfg.wall.x[1] - cfg.wall.x[0]) / (cfg.wall.z[1] - cfg.wall.z[0]),
    )


def _stage_photo(ctx) -> dict:
    cfg: Config = ctx["cfg"]
    if cfg.simulate is None:
        p = _load(cfg, cfg.photo.path)
        out = {"photo": p.image.float(), "valid": p.valid, "meta": json_ready(p.meta, default=str)}
        frame = flat = None
        if cfg.photo.ambient is not None:
            a = _load(cfg, cfg.photo.ambient)
            check_frame(p, a, f"photo.ambient {cfg.photo.ambient}")
            frame, frame_name = a.image.float(), f"photo.ambient {cfg.photo.ambient}"
            out["valid"] = out["valid"] & a.valid
            out["meta"]["ambient_frame"] = json_ready(a.meta, default=str)
        if cfg.photo.flat is not None:
            f = _load(cfg, cfg.photo.flat)
            check_frame(p, f, f"photo.flat {cfg.photo.flat}")
            flat, flat_name = f.image.float(), f"photo.flat {cfg.photo.flat}"
            out["valid"] = out["valid"] & f.valid
            out["meta"]["flat_frame"] = json_ready(f.meta, default=str)
        if cfg.photo.truth is not None:  # in unknown units: scaled to the photo's in evaluate
            out["truth_scene"] = load_scene_image(cfg.photo.truth, cfg.scene.resolution).float()
            out["truth_scaled"] = True
    else:
        if cfg.photo.path is not None:
            raise PeriscopeError(
                f"photo.path: {cfg.photo.path} would not be read: the config also has a simulate "
                "section, which makes the photo; drop one of them (`torchperiscope reconstruct PHOTO` "
                "ignores the simulate section)"
            )
        for key in ("ambient", "flat"):
            if getattr(cfg.photo, key) is not None:
                raise PeriscopeError(
                    f"photo.{key}: a measured {key} frame goes with a loaded photo (photo.path, or "
                    f"`torchperiscope reconstruct PHOTO --{key} FRAME`); a simulated run takes one with "
                    f"simulate.{key}_frame: true"
                )
        if cfg.photo.truth is not None:
            raise PeriscopeError(
                "photo.truth: a ground-truth image goes with a loaded photo; a simulated run's truth "
                "is its simulate.scene"
            )
        sim, gt, truth = simulate_from_config(cfg)
        H, W = cfg.photo.resolution
        out = {
            "photo": sim.photo[0],
            "valid": torch.ones(1, H, W, dtype=torch.bool),
            "truth_scene": gt.float(),
            "true_position": list(map(float, truth)),
            "meta": json_ready(sim.meta, default=str),
        }
        frame, frame_name = sim.ambient_frame, "simulate.ambient_frame"
        flat, flat_name = sim.flat_frame, "simulate.flat_frame"
        frame, flat = (None if v is None else v[0] for v in (frame, flat))
    photo, meta = out["photo"], out["meta"]
    if frame is not None:
        photo, sbr = subtract_ambient(photo, frame.to(photo.dtype), frame_name)
        meta["sbr_measured"] = sbr
    if flat is not None:
        photo, out["valid"], info = flat_field(photo, flat.to(photo.dtype), out["valid"], flat_name)
        meta["flat_field"] = info
        if frame is not None:
            frame = flat_field(frame.to(photo.dtype), flat.to(photo.dtype), out["valid"], flat_name)[0]
    valid = float(out["valid"].double().mean())
    meta["valid_fraction"] = valid  # after the frames' masks too (the loader's is the photo's own)
    if valid < VALID_WARNING:
        saturated = 100 * meta.get("saturated_fraction", 0.0)
        warnings.warn(
            f"photo: only {100 * valid:.1f} % of the pixels are valid ({saturated:.1f} "
            "% of the native pixels saturated; a bin with one is invalid, and the ambient and flat frames "
            "mask theirs): the estimate rests on what is left; expose for the wall's light, not its "
            "brightest spot",
            UserWarning,
            stacklevel=2,
        )
    mean = photo.double().mean((-2, -1))
    if bool((mean <= 0).any()):
        what = " minus its ambient frame" if frame is not None else ""
        raise PeriscopeError(
            f"photo: the photo{what} has channel means {[float(f'{v:.3g}') for v in mean.tolist()]}: "
            "expected linear radiance, positive on average (a black-level or exposure problem?)"
        )
    clipped = meta.get("negative_fraction", 0.0)
    if clipped > 0.25:
        warnings.warn(
            f"photo: {100 * clipped:.0f} % of the pixels were negative and clipped to 0 (black level "
            "too high, or a wrong colour matrix): the photo's light is biased up",
            UserWarning,
            stacklevel=2,
        )
    out["photo"] = photo.float()
    if frame is not None and cfg.photo.ambient_drift:
        out["ambient"] = frame.float()
    return out


VALID_WARNING = 0.5  # warn when fewer of the photo's pixels are valid (saturated, or masked by a frame)
DRIFT_WARNING = 0.1  # warn when the estimated drift of the ambient light exceeds this in a channel


def _percent(values) -> str:
    return " / ".join(f"{100 * float(v):+.1f}" for v in values)


def _frame(ctx) -> torch.Tensor | None:
    """(1, C, H, W) the ambient frame whose drift the scores profile out (``photo.ambient_drift``)."""
    a = ctx["photo"].get("ambient")
    return None if a is None else a[None].double()


def _photo(ctx, stage: str = "refine", eps=None) -> torch.Tensor:
    """(C, H, W) the photo as ``stage``'s estimate saw it (or with drift ``eps``): minus the drift
    times the ambient frame when ``photo.ambient_drift`` estimated one (the photo's lamps ``1 +
    drift`` times the frame's)."""
    photo = ctx["photo"]["photo"]
    eps = (ctx.get(stage) or {}).get("ambient_drift") if eps is None else eps
    if eps is None:
        return photo
    return photo - torch.tensor(eps, dtype=photo.dtype)[:, None, None] * ctx["photo"]["ambient"]


def _drift_summary(drift) -> dict:
    """The estimated drift (a (1, C) tensor or None) for a stage's output, warned when large."""
    if drift is None:
        return {}
    from .localization import DRIFT_MAX

    eps = drift[0].tolist()
    if max(abs(v) for v in eps) >= DRIFT_MAX * (1 - 1e-9):
        warnings.warn(
            f"photo.ambient_drift: the drift estimate {_percent(eps)} % (R, G, B) ends on its bound "
            f"(+-{100 * DRIFT_MAX:.0f} %): the frame does not determine it (its light lies in the fitted "
            "wall background, or it is no ambient frame of this photo); set photo.ambient_drift: false, "
            "or lower the background degree (localize.background, refine.background)",
            UserWarning,
            stacklevel=3,
        )
    elif max(abs(v) for v in eps) > DRIFT_WARNING:
        warnings.warn(
            f"photo.ambient_drift: the ambient light changed by {_percent(eps)} % (R, G, B) between the "
            "ambient frame and the photo; a change that large is rarely a pure dimming (lights switched, "
            "moved or flickering), and a change of the light's shape stays in the photo",
            UserWarning,
            stacklevel=3,
        )
    return {"ambient_drift": eps}


def simulate_from_config(cfg: Config):
    """The photo that ``cfg.simulate`` describes (float64, (1, C, H, W) in ``sim.photo``), rendered as
    the pipeline does: returns (:class:`~torchperiscope.simulate.SimulatedPhoto`, truth scene
    (3, h, w), true pose (``simulate.position`` or ``occluder.position``))."""
    from .simulate import simulate_photo

    s = cfg.simulate
    if s is None:
        raise PeriscopeError("simulate: the config has no simulate section")
    gt = load_scene_image(s.scene, s.resolution)
    truth = s.position or cfg.occluder.position
    sim = simulate_photo(
        gt[None],
        build_geometry(cfg, scene=s.resolution),
        build_occluder(cfg),
        pose_tensor(cfg, truth),
        photo_resolution=s.photo_resolution,
        quadrature=s.quadrature,
        emitter=s.emitter if s.emitter is not None else cfg.model.emitter,
        snr_db=s.snr_db,
        sbr=s.sbr,
        poisson_peak=s.poisson_peak,
        generator=torch.Generator().manual_seed(s.seed),
        ambient_frame=s.ambient_frame,
        frame_drift=s.frame_drift,
        frame_exposures=cfg.photo.ambient_exposures,
        lamp_shadows=s.lamp_shadows,
        lamp_distance=s.lamp_distance,
        lamp_height=s.lamp_height,
        vignetting_distance=s.vignetting,
        flat_frame=s.flat_frame,
    )
    return sim, gt, truth


def _stage_emitter(ctx) -> dict:
    """``localize.emitter_fit``: the scene's emitter profile, chosen among the listed ones and
    ``model.emitter`` by the photo ({} without the option). With a search the search runs once per
    profile, and the profile whose search ends with the best score is the run's: a joint search
    over pose and profile, since a profile's signature in the photo is coupled to the pose's (at
    the estimate that a Lambertian model gave Table 1's LCD photo, 128 mm off, cos^1 x cos^25
    scored 883 log units above the true cos^1 x cos^18). With a known pose each profile is scored
    there (:func:`~torchperiscope.localization.emitter_scores`, on the search's last model). The
    later stages model the scene with the chosen profile (and the localize stage takes its search)."""
    cfg: Config = ctx["cfg"]
    if cfg.localize.emitter_fit is None:
        return {}
    from .localization import localize

    own = list(cfg.model.emitter)
    emitters = [list(e) for e in cfg.localize.emitter_fit]
    emitters += [] if own in emitters else [own]
    photo, valid = ctx["photo"]["photo"][None].double(), ctx["photo"]["valid"][None]
    t0, out = time.perf_counter(), {}
    if cfg.occluder.search is None:
        scores = _emitter_scores_at(cfg, photo, valid, cfg.occluder.position, emitters, refined=False)
    else:
        scores, searches = [], []
        for e in emitters:
            c = with_emitter(cfg, e)
            res = localize(
                photo,
                build_geometry(c),
                build_occluder(c),
                search_box(c),
                valid=valid,
                verbose=progress_enabled(),
                **localize_options(c),
            )
            scores.append(float(res.score[0]))
            searches.append(_search_summary(res))
            if progress_enabled():
                print(
                    f"emitter cos^{e[0]:g} x cos^{e[1]:g}: search score {scores[-1]:.1f}, estimate "
                    f"{' '.join(f'{v:.4f}' for v in res.position[0, :3].tolist())} m",
                    file=sys.stderr,
                    flush=True,
                )
    k = max(range(len(emitters)), key=scores.__getitem__)
    if cfg.occluder.search is not None:  # the chosen search, its tensor on its own (stage values)
        out["search"] = {key: v for key, v in searches[k].items() if key != "score_map"}
        out["search_score_map"] = searches[k]["score_map"]
        out["positions"] = [r["position"] for r in searches]
    if emitters[k] != own:
        warnings.warn(
            f"model.emitter: the profile cos^{emitters[k][0]:g} x cos^{emitters[k][1]:g} (horizontal x "
            f"vertical) explains the photo {scores[k] - scores[emitters.index(own)]:.0f} log units better "
            f"than the configured cos^{own[0]:g} x cos^{own[1]:g} (localize.emitter_fit"
            f"{', each searched' if cfg.occluder.search is not None else ', at the known pose'}); the "
            "run models the scene with it",
            UserWarning,
            stacklevel=2,
        )
    return {
        "emitter": emitters[k],
        "emitters": emitters,
        "scores": scores,
        "configured": own,
        "seconds": time.perf_counter() - t0,
        **out,
    }


def _emitter_scores_at(cfg: Config, photo, valid, position, emitters, refined: bool) -> list[float]:
    """Each of ``emitters``' score of the photo (1, C, H, W) at ``position`` on the last model of
    the search (or of the refinement, ``refined``), with the run's score options
    (:func:`~torchperiscope.localization.emitter_scores`)."""
    from .localization import emitter_scores

    scene_res, wall_res, width, background, method = _last_model(cfg, refined)
    return emitter_scores(
        photo,
        build_geometry(cfg, scene=scene_res, wall=wall_res),
        build_occluder(cfg),
        pose_tensor(cfg, position),
        emitters,
        valid=valid,
        method=method,
        background=background,
        gain=cfg.localize.gain,
        quadrature=cfg.localize.quadrature,
        visibility="soft",
        width=width,
    )[0].tolist()


def _stage_localize(ctx) -> dict:
    cfg: Config = ctx["cfg"]
    if cfg.occluder.search is None:
        position = list(map(float, cfg.occluder.position))
        return {"position": position, "localized": False, **_drift_at(ctx, position)}
    from .localization import localize

    fit = ctx.get("emitter") or {}
    if "search" in fit:  # the emitter stage searched with this profile
        out = {**fit["search"], "score_map": fit["search_score_map"]}
    else:
        out = _search_summary(
            localize(
                ctx["photo"]["photo"][None].double(),
                build_geometry(cfg),
                build_occluder(cfg),
                search_box(cfg),
                valid=ctx["photo"]["valid"][None],
                verbose=progress_enabled(),
                **localize_options(cfg),
            )
        )
    if not cfg.refine.enabled:  # no refinement to profile the drift out: it is scored at the estimate
        out.update(_drift_at(ctx, out["position"]))
    return out


def _search_summary(res) -> dict:
    """The localize stage's values from a :class:`~torchperiscope.localization.LocalizationResult`
    of one photo."""
    out = {
        "position": [float(v) for v in res.position[0]],
        "localized": True,
        "score_contrast": float(res.contrast[0]),
        "reliable": bool(res.reliable[0]),
        "stage_positions": [[float(v) for v in st["best"][0]] for st in res.stages],
        "seconds": dict(res.timings),
        "score_map": res.score_map[0].float(),
        "score_axes": [list(map(float, a)) for a in res.score_axes],
    }
    if res.candidates is not None:  # localize.beam: every followed candidate's end and score
        out["candidates"] = res.candidates[0].tolist()
        out["candidate_scores"] = res.candidate_scores[0].tolist()
    return out


def _drift_at(ctx, position) -> dict:
    """With ``photo.ambient_drift`` and a pose that no refinement follows (a known pose, or the
    search's with ``refine.enabled: false``): the drift scored at that pose on the refinement's last
    model (its wall no finer than the photo)."""
    frame = _frame(ctx)
    if frame is None:
        return {}
    from .localization import localization_score

    cfg: Config = ctx["cfg"]
    scene_res, wall_res, width, background, method = _last_model(cfg, True)
    photo = ctx["photo"]["photo"]
    wall_res = tuple(min(a, b) for a, b in zip(wall_res, photo.shape[-2:], strict=True))  # never binned up
    res = localization_score(
        photo[None].double(),
        build_geometry(cfg, scene=scene_res, wall=wall_res),
        build_occluder(cfg),
        pose_tensor(cfg, position)[None],
        valid=ctx["photo"]["valid"][None],
        frame=frame,
        frame_noise=1.0 / cfg.photo.ambient_exposures,
        **{**_score_options(cfg), "method": method, "background": background},
        visibility="soft",
        width=width,
    )
    return _drift_summary(res.drift[:, 0])


def _operator(cfg: Config, position, geom=None, cache: dict | None = None):
    """The transport operator at the working resolutions for an occluder position, shared by the
    channels: the compressed Kronecker factors on the separable path (cards), else the dense
    matrix (:func:`~torchperiscope.transport.transport_operator`). ``cache``: a run's dict that
    keeps the last position's operator (a mesh's dense matrix takes seconds to build, and the
    refined pose's is used twice); only with the working geometry (``geom`` None)."""
    from .transport import transport_operator

    key = tuple(float(v) for v in position)
    if cache is not None and geom is None and key in cache:
        return cache[key]
    device, dtype = _device_dtype(cfg)
    op = transport_operator(
        geom or build_geometry(cfg),
        build_occluder(cfg),
        pose_tensor(cfg, position, dtype).to(device),
        dtype=dtype,
        device=device,
        **_transport_kw(cfg),
    )
    if cache is not None and geom is None:
        cache.clear()
        cache[key] = op
    return op


def _operators(ctx) -> dict:
    """The run's operator cache (:func:`_operator`), kept in the runner's context, not on disk."""
    return ctx.setdefault("operators", {})


def _last_model(cfg: Config, refined: bool):
    """(scene, wall, soft width, background, method) of the model that made an estimate: the
    refinement's last width when ``refined``, else the search's last stage."""
    L, R = cfg.localize, cfg.refine
    if refined:
        opts = refine_options(cfg)
        scene_res, wall_res, width = R.scene_resolutions[-1], R.wall_resolutions[-1], R.widths[-1]
        background, method = opts["background"], opts["method"]
    else:
        scene_res, wall_res, width = L.scene_resolution, L.wall_resolution, L.widths[-1]
        background, method = L.background, L.method
    # localize's resolutions: one pair, or one per width (the last is the estimate's)
    scene_res, wall_res = (
        tuple(r[-1] if isinstance(r[0], list | tuple) else r) for r in (scene_res, wall_res)
    )
    return scene_res, wall_res, width, background, method


def _wall_gain(cfg: Config, photo, valid, position, refined: bool):
    """The free wall gain (``localize.gain``) fitted at ``position`` on the estimate's model, at the
    photo's resolution (C, H, W), and its summary for result.json (``wall_gain``: its range, the
    range noise alone gives, which channels it divides); (None, {}) without one.

    The gain multiplies all the model's light, the hidden scene's and the background's, as a lens's
    vignetting and the wall's albedo do (:func:`~torchperiscope.analysis.gain_test`'s fit, the
    noise estimated from the photo), so the photo divided by it is the model without it. A
    channel whose gain the photo does not resolve (:meth:`~torchperiscope.analysis.GainTest.resolved`)
    keeps gain 1 and is warned: where a free background of high degree spans most of the gain's
    columns the fit follows the noise (``configs/ambient.yaml`` with 8 % vignetting and ``gain: 2``:
    gains of -1.1 to 1.7, and divided out they made the scene 38 times too bright, -32.85 dB)."""
    degree = cfg.localize.gain
    if degree is None:
        return None, {}
    from .analysis import RESOLVED_RANGE, gain_test
    from .localization import gain_image

    scene_res, wall_res, width, background, _ = _last_model(cfg, refined)
    y = photo[None].double()
    test = gain_test(
        y,
        build_geometry(cfg, scene=scene_res, wall=wall_res),
        build_occluder(cfg),
        pose_tensor(cfg, position),
        _model_sigma(y, valid[None], wall_res)[1],
        degree=degree,
        valid=valid[None],
        background=background,
        quadrature=cfg.localize.quadrature,
        emitter=cfg.model.emitter,
        width=width,
    )
    gain = gain_image(test.coefficients, degree, wall_res, tuple(photo.shape[-2:])).to(photo.dtype)
    resolved = test.resolved()
    summary = {
        "min": gain.amin((1, 2)).tolist(),
        "max": gain.amax((1, 2)).tolist(),
        "range": test.range.tolist(),
        "range_se": test.range_se.tolist(),
        "applied": resolved.tolist(),
    }
    if not bool(resolved.all()):
        off = [c for c, ok in enumerate(resolved.tolist()) if not ok]
        bg = f" (a degree-{background} background spans most of its columns)" if background else ""
        warnings.warn(
            f"localize.gain: the photo does not resolve the degree-{degree} wall gain in channel(s) "
            f"{off}{bg}: its fit there varies by "
            + ", ".join(f"{100 * summary['range'][c]:.0f} %" for c in off)
            + " peak to peak, where the noise alone gives about "
            + ", ".join(f"{100 * summary['range_se'][c]:.0f} %" for c in off)
            + f" (range_se; resolved beyond {RESOLVED_RANGE:g} times that), so those channels are "
            "recovered without it (gain 1); the search and the refinement profiled it out all the "
            "same; a flat field (photo.flat) or an ambient frame (photo.ambient) lets the photo tell "
            "the gain apart",
            UserWarning,
            stacklevel=3,
        )
        gain = torch.where(resolved[:, None, None].to(gain.device), gain, torch.ones_like(gain))
    return gain, {"wall_gain": summary}


def _model_sigma(photo, valid, wall_res) -> tuple[torch.Tensor, float]:
    """The photo's (1, C, H, W) white-noise level per pixel and channel (C,)
    (:func:`~torchperiscope.analysis.noise_sigma`), and per pixel of a ``wall_res`` model wall,
    channels pooled (rebinned)."""
    from .analysis import noise_sigma, rebinned_sigma

    sigma_photo = noise_sigma(photo, valid)[0]
    pooled = float(sigma_photo.square().mean().sqrt())
    return sigma_photo, rebinned_sigma(pooled, tuple(photo.shape[-2:]), wall_res)


def _solve(cfg: Config, photo, valid, position, gain=None, cache=None):
    """TV-FISTA at ``position``; a fitted wall ``gain`` (C, H, W) divides the photo first;
    ``cache`` as :func:`_operator`'s."""
    from .solvers import tv_fista

    if gain is not None:
        photo = photo / gain.to(photo.dtype).clamp_min(0.05)
    op = _operator(cfg, position, cache=cache)
    S = cfg.solver
    device, dtype = op.device, op.dtype
    with progress(total=S.iterations, desc="TV-FISTA") as bar:

        def tick(it, f, hist) -> None:  # a truthy return would stop the solver
            bar.update(1)

        f, hist = tv_fista(
            op,
            photo[None].to(device=device, dtype=dtype),
            S.lam,
            weights=valid[None].to(device, dtype),
            differencing=S.differencing,
            upper=S.upper_bound,
            max_iter=S.iterations,
            tol=S.tol,
            monotone=S.monotone,
            background=S.background,
            callback=tick,
        )
    dark = [c for c in range(f.shape[1]) if not bool((f[0, c] > 0).any())]
    if dark:
        warnings.warn(
            f"solver: the recovered scene is zero everywhere in channel(s) {dark}: the model attributes "
            "none of the photo's light to the hidden scene (a photo without the occluder's shadows, e.g. "
            "constant, or a wrong occluder pose or geometry)",
            UserWarning,
            stacklevel=3,
        )
    return f[0].float().cpu(), hist


def _stage_reconstruct(ctx) -> dict:
    cfg: Config = ctx["cfg"]
    photo, valid = _photo(ctx, "localize"), ctx["photo"]["valid"]  # a known pose's drift, if any
    position = ctx["localize"]["position"]
    gain, summary = _wall_gain(cfg, photo, valid, position, refined=False)
    f, hist = _solve(cfg, photo, valid, position, gain, _operators(ctx))
    obj = torch.stack(hist.objective).double().mean((1, 2)) if hist.objective else torch.zeros(0)
    return {
        "scene": f,
        "objective": obj,
        "iterations": hist.n_iter,
        "converged": bool(hist.converged),
        **summary,
    }


def _refine(ctx, cfg: Config, position, **options):
    """:func:`~torchperiscope.localization.refine` of the run's photo (its ambient frame's drift
    profiled, if kept) from ``position`` with ``cfg``'s options, ``options`` overriding them."""
    from .localization import refine

    return refine(
        ctx["photo"]["photo"][None].double(),
        build_geometry(cfg),
        build_occluder(cfg),
        pose_tensor(cfg, position),
        valid=ctx["photo"]["valid"][None],
        frame=_frame(ctx),
        frame_noise=1.0 / cfg.photo.ambient_exposures,
        **{**refine_options(cfg), **options},
    )


def _stage_refine(ctx) -> dict:
    cfg: Config = ctx["cfg"]
    start = ctx["localize"]["position"]
    if cfg.occluder.search is None or not cfg.refine.enabled:  # the localization's drift, if any
        drift = {k: v for k, v in ctx["localize"].items() if k == "ambient_drift"}
        return {"position": start, "scene": ctx["reconstruct"]["scene"], "refined": False, **drift}
    valid = ctx["photo"]["valid"]
    res = _refine(ctx, cfg, start, verbose=progress_enabled())
    drift = _drift_summary(res.drift)
    photo = _photo(ctx, eps=drift.get("ambient_drift"))
    position = [float(v) for v in res.position[0, :3]]
    gain, summary = _wall_gain(cfg, photo, valid, position, refined=True)
    f, _ = _solve(cfg, photo, valid, position, gain, _operators(ctx))
    return {
        "position": position,
        "scene": f,
        "refined": True,
        **drift,
        **summary,
        "seconds": dict(res.timings),
        "loss": res.history["loss"].double().flatten(),
        "step_width": res.history["width"].double(),
        "trajectory": res.history["position"].double().reshape(-1, 3),
        "starts": [
            {"start": a.tolist(), "end": e.tolist(), "score": float(v) if bool(v.isfinite()) else None}
            for a, e, v in zip(res.starts[0], res.ends[0], res.end_scores[0], strict=True)
        ],
        "chosen_start": int(res.chosen[0]),
        "ambiguity_m": float(res.ambiguity[0]) if bool(res.ambiguity[0].isfinite()) else None,
        "contrast": float(res.contrast[0]),
        "hops": int(res.hops[0]),
        **(
            {}
            if res.neighbour_deficit is None
            else {
                "neighbours": {
                    "offsets_m": res.neighbour_offsets[0].tolist(),
                    "deficit": res.neighbour_deficit[0].tolist(),
                }
            }
        ),
    }


def _stage_evaluate(ctx) -> dict:
    cfg: Config = ctx["cfg"]
    from .analysis import cfov_polygon
    from .geometry import area_resample
    from .metrics import compare
    from .solvers import NormalEquations, fit_scale, select_lambda

    geom = build_geometry(cfg)
    position = ctx["refine"]["position"]
    out: dict[str, Any] = {"metrics": {}}
    out["cfov_polygon"] = torch.as_tensor(
        cfov_polygon(geom, build_occluder(cfg), pose_tensor(cfg, position))[0]
    )
    truth = ctx["photo"].get("truth_scene")
    if truth is not None:
        op = _operator(cfg, position, cache=_operators(ctx))
        gt = area_resample(torch.as_tensor(truth)[None].double(), geom.scene.resolution)
        y = _photo(ctx)[None].to(device=op.device, dtype=op.dtype)
        w = ctx["photo"]["valid"][None].to(device=op.device, dtype=op.dtype)
        f = ctx["refine"]["scene"][None]
        m = out["metrics"]
        if ctx["photo"].get("truth_scaled"):  # photo.truth: into the photo's units through the model
            S = cfg.solver
            gains = fit_scale(op, gt.to(device=op.device, dtype=op.dtype), y, w, S.differencing, S.background)
            gt = gt * gains.cpu()[..., None, None]
            m["truth_gains"] = gains[0].tolist()
        m.update(compare(f, gt))
        m["localization_only"] = compare(ctx["reconstruct"]["scene"][None], gt)
        # one Gram for LS and the grid
        normal = NormalEquations(op, y, w, cfg.solver.differencing, cfg.solver.background)
        ls = normal(0.0).cpu()
        m["least_squares"] = compare(ls, gt)
        lam, tk, _ = select_lambda(lambda lam: normal(lam).cpu(), gt.to(y.dtype), TIKHONOV_GRID)
        m["tikhonov"] = {**compare(tk, gt), "lam": lam}
        tp = ctx["photo"].get("true_position")
        if tp is not None:
            m["occluder_error_m"] = float(np.linalg.norm(np.subtract(position, tp)))
            m["localization_error_m"] = float(np.linalg.norm(np.subtract(ctx["localize"]["position"], tp)))
        out["truth_at_resolution"] = gt[0].float()
        out["baseline_least_squares"], out["baseline_tikhonov"] = ls[0].float(), tk[0].float()
    if cfg.analysis.pose_crb and cfg.occluder.search is not None:
        out["pose_crb"] = _pose_uncertainty(ctx, position)
    if cfg.analysis.pose_check and cfg.occluder.search is None:
        out["pose_check"] = _pose_check(ctx, position)
    if cfg.localize.emitter_fit is not None:
        out["emitter_check"] = _emitter_check(ctx, position)
    if cfg.analysis.crb:
        from .analysis import crb_map

        g = build_geometry(cfg, scene=cfg.analysis.crb_resolution, wall=(63, 63))
        cm = crb_map(
            g,
            build_occluder(cfg),
            pose_tensor(cfg, position),
            sigma=cfg.analysis.noise_sigma,
            **_transport_kw(cfg),
        )
        out["crb_occluded"], out["crb_unoccluded"] = cm.occluded[0].float(), cm.unoccluded[0].float()
        out["crb_summary"] = json_ready(cm.summary()[0], default=str)
    return out


def _emitter_check(ctx, position) -> dict:
    """The emitter stage's profiles scored again at the run's estimate (or the known pose) on its
    last stage's model (:func:`~torchperiscope.localization.emitter_scores`): their scores, the
    best, and its lead over the run's profile (0 where the run's is the best; warned beyond
    ``EMITTER_WARNING`` log units)."""
    cfg: Config = ctx["cfg"]
    emitters, own = ctx["emitter"]["emitters"], list(cfg.model.emitter)
    t0 = time.perf_counter()
    photo, valid = _photo(ctx)[None].double(), ctx["photo"]["valid"][None]
    scores = _emitter_scores_at(cfg, photo, valid, position, emitters, refined=ctx["refine"]["refined"])
    k = max(range(len(emitters)), key=scores.__getitem__)
    lead = scores[k] - scores[emitters.index(own)]
    if lead > EMITTER_WARNING:
        warnings.warn(
            f"model.emitter: at the estimate the profile cos^{emitters[k][0]:g} x cos^{emitters[k][1]:g} "
            f"scores {lead:.0f} log units above the run's cos^{own[0]:g} x cos^{own[1]:g}, which the "
            "searches preferred: the profile and the pose are not both right",
            UserWarning,
            stacklevel=3,
        )
    return {"scores": scores, "best": emitters[k], "lead": lead, "seconds": time.perf_counter() - t0}


def _pose_check(ctx, position) -> dict:
    """A known pose (no ``occluder.search``) checked against the photo: ``POSE_CHECK_ITERATIONS``
    L-BFGS iterations of the refinement's first width from it (its coarse model and the score, one
    start, no hops; :func:`~torchperiscope.localization.refine`), and how much better the photo
    explains the pose they reach (``score_gain``, log units). Beyond ``POSE_CHECK_GAIN`` the given
    pose is off, and the scene recovered there loses detail: warned, with the way the photo
    points."""
    cfg: Config = ctx["cfg"]
    R = cfg.refine
    photo = ctx["photo"]["photo"]
    wall = [min(m, n) for m, n in zip(R.wall_resolutions[0], photo.shape[-2:], strict=True)]
    first = dict(  # on a photo smaller than that model, its wall at the photo's resolution
        widths=R.widths[:1],
        model_scene=R.scene_resolutions[:1],
        model_wall=[wall],
        iterations=[POSE_CHECK_ITERATIONS],
    )
    t0 = time.perf_counter()
    try:
        with warnings.catch_warnings():  # the refinement's own checks are not this one's
            warnings.simplefilter("ignore")
            res = _refine(ctx, cfg, position, spread=(), hops=0, **first)
    except PeriscopeError as e:  # e.g. a step that would take the occluder out of the room
        warnings.warn(f"pose_check: not computed ({e})", UserWarning, stacklevel=2)
        return {"error": str(e)}
    # the first evaluation is at the given pose (u = 0): the objective there is minus its score
    gain = float(res.end_scores[0, 0] + res.history["loss"][0, 0])
    moved = [float(v) for v in res.position[0, :3]]
    step = [1e3 * (a - b) for a, b in zip(moved, position, strict=True)]
    out = {"position": moved, "moved_m": 1e-3 * math.hypot(*step), "score_gain": gain}
    out["seconds"] = time.perf_counter() - t0
    if gain > POSE_CHECK_GAIN:
        message = (
            f"occluder.position: the photo prefers a pose at least {math.hypot(*step):.1f} mm away "
            f"({' / '.join(f'{v:+.1f}' for v in step)} mm in x / y / z), which it explains {gain:.0f} "
            "log units better on the refinement's first model: the given pose is off, and the scene "
            "recovered there loses detail (measure it again, or localize it: occluder.search)"
        )
        _warn(out, "warning", message)
    return out


# a known pose: warn when POSE_CHECK_ITERATIONS iterations from it gain more than this many log
# units (as SHIFT_DEFICIT_WARNING; Table 1's photo on its 24^2 x 42^2 model: 7.5 at the truth, 4.7
# for a pose 2 mm off in x, 74-77 for 5 mm off in x or y; README *A known pose*)
POSE_CHECK_ITERATIONS = 2
POSE_CRB_WARNING_M = 0.005  # warn when the photo bounds a translation component less tightly
# warn when a lattice neighbour of the estimate (shift_neighbours) scores within this many log units:
# the chance that noise, and a model error as large, make it win is Phi(-sqrt(deficit / 4)) > 1e-3
SHIFT_DEFICIT_WARNING = 4 * statistics.NormalDist().inv_cdf(1 - 1e-3) ** 2  # 38.2
POSE_CHECK_GAIN = SHIFT_DEFICIT_WARNING
FIT_CHI2_WARNING = 4.0  # warn when the model's residual RMS exceeds twice the noise
# localize.gain_fallback: a gain test below this p, with a fitted gain varying by more than this
# peak to peak (right photometry reads 0.7-1.4 %, and a 2 % error already moves the pose by cm)
GAIN_FALLBACK_P = 1e-2
GAIN_FALLBACK_RANGE = 0.03


def _gain_matters(p_value: float, span: float) -> bool:
    """A gain test that is significant (p < ``GAIN_FALLBACK_P``) with a gain large enough to move
    the pose (its resolved peak-to-peak ``span`` > ``GAIN_FALLBACK_RANGE``, see
    :meth:`~torchperiscope.analysis.GainTest.resolved_range`): warned, and the fallback's rule."""
    return p_value < GAIN_FALLBACK_P and span > GAIN_FALLBACK_RANGE


GAIN_TEST_P_WARNING = 1e-4  # warn when a degree-2 wall gain explains this significantly more ...
# ... and varies by more than this peak to peak: right photometry reads 0.2 % (a noise-free render,
# the model's own error) to 1.6 % (45 dB), a 2 % albedo error 4.6 % at the estimate it moved 22 mm
GAIN_WARNING_RANGE = 0.02


def _warn(out: dict, key: str, message: str) -> None:
    """Warn (pointing at the stage that called the check) and keep the message in ``out[key]``."""
    warnings.warn(message, UserWarning, stacklevel=3)
    out[key] = message


def _model_floor(cfg: Config, scene: torch.Tensor, occ, pose, geometry, model: dict) -> torch.Tensor:
    """The estimate's model's own error per channel (C,), relative to a photo's RMS: how closely it
    fits the recovered ``scene`` (C, h, w) as the finer reconstruction model (``cfg.model``: its
    quadrature and visibility, the photo's resolution) renders it with ``occ`` at ``pose`` (1, P),
    the scene free on ``geometry``'s grid (``model``: background, quadrature, width, emitter). No
    model explains a photo better than that, whatever the noise: a noise-free render of Table 1's card leaves
    1.6-2.5e-4 of its RMS to the 32^2 x 63^2 refinement model, and this reads 2.5-2.9e-4 there."""
    from .analysis import fit_chi2
    from .geometry import area_resample
    from .transport import render

    M = cfg.model
    fine = render(
        scene[None].double(),
        build_geometry(cfg),
        occ,
        pose,
        quadrature=M.quadrature,
        visibility=M.visibility,
        width=M.soft_width,
        emitter=M.emitter,
    )
    chi2 = fit_chi2(fine, geometry, occ, pose, 1.0, **model)
    rms = area_resample(fine, geometry.wall.resolution)[0].square().mean((-2, -1)).sqrt()
    return torch.where(rms > 0, chi2.sqrt() / rms.clamp_min(torch.finfo(rms.dtype).tiny), 0.0)


def _pose_uncertainty(ctx, position) -> dict:
    """The Cramér–Rao bound of the estimated pose (:func:`~torchperiscope.analysis.pose_crb`) on the
    model of the estimate's last stage (the refinement's, else the search's), at the estimate and
    the recovered scene, with what that model left free: a gain per channel, every scene patch and
    the scene's placement, the wall polynomial, the drift images; a configured rotation is held
    fixed, as in the search. The noise level is estimated from the photo
    (:func:`~torchperiscope.analysis.noise_sigma`). Where a translation's 1-sd bound exceeds
    ``POSE_CRB_WARNING_M``, :func:`_placement` tells whether the scene's lit edges fix its
    placement, and warns if not (or if even then): the photo does not pin the pose down, whatever
    the optimizer did; and,
    from :func:`~torchperiscope.analysis.fit_chi2` on the same model, when the model leaves more
    than ``FIT_CHI2_WARNING`` times the noise variance unexplained; and when the photometry is
    trusted (no ``localize.gain``), from :func:`~torchperiscope.analysis.gain_test`, when a degree-2
    wall gain would explain significantly more and vary by more than ``GAIN_WARNING_RANGE`` (p
    below ``GAIN_TEST_P_WARNING``; the range where the photo resolves it, not one that a free
    background leaves to the noise), or matters (:func:`_gain_matters`): vignetting or an uneven
    wall, which such a model reads as occluder position. Both tests measure the residual against
    the noise and the model's own error (:func:`_model_floor`) together, ``sqrt(sigma^2 + (floor
    rms)^2)`` per channel: a noise-free render is explained to the model's error, not to zero; the
    pose bound is the noise's alone."""
    from .analysis import fit_chi2, gain_test, pose_crb
    from .geometry import area_resample
    from .operators import polynomial_basis

    cfg: Config = ctx["cfg"]
    L = cfg.localize
    scene_res, wall_res, width, background, method = _last_model(cfg, ctx["refine"]["refined"])
    photo, valid = _photo(ctx)[None].double(), ctx["photo"]["valid"][None]
    sigma_photo, sigma = _model_sigma(photo, valid, wall_res)
    if not sigma > 0:  # a noise-free photo (simulated without noise, or constant): no bound to give
        message = "pose_crb: not computed (the photo shows no noise to bound the pose with)"
        warnings.warn(message, UserWarning, stacklevel=2)
        return {"error": message, "noise_sigma_photo": sigma_photo.tolist()}
    g = build_geometry(cfg, scene=scene_res, wall=wall_res)
    model = dict(quadrature=L.quadrature, width=width, emitter=cfg.model.emitter)
    t0 = time.perf_counter()
    fit = dict(valid=valid, background=background, **model)
    occ, pose = build_occluder(cfg), pose_tensor(cfg, position)
    floor = _model_floor(cfg, ctx["refine"]["scene"], occ, pose, g, dict(background=background, **model))
    binned = area_resample(photo, wall_res)[0]  # (C, h, w)
    rms = binned.square().mean((-2, -1)).sqrt()
    sigma_fit = (sigma**2 + (floor * rms) ** 2).sqrt()  # the noise and the model's own error
    args = (photo, g, occ, pose, sigma_fit)
    test = None
    if L.gain is None:  # the photometry is trusted: test it
        test = gain_test(*args, **fit)
        chi2 = test.chi2
    else:
        chi2 = fit_chi2(*args, gain=L.gain, **fit)
    nu, frame = None, ctx["photo"].get("ambient")
    if frame is not None:  # each channel's drift was estimated
        nu = area_resample(frame[None].double(), wall_res)[0][:, None]  # (C, 1, H, W)
    if L.gain is not None:  # a free wall gain, linearized at the photo: q_k * photo_c per channel
        gain_nu = polynomial_basis(*wall_res, L.gain, False, photo.dtype) * binned[:, None]
        nu = gain_nu if nu is None else torch.cat([nu, gain_nu], 1)
    scene = area_resample(ctx["refine"]["scene"][None].double(), scene_res)
    # every patch free, the scene's placement too (shift), and the background, drift and gain images
    bound = functools.partial(
        pose_crb, g, occ, pose, scene, sigma, background=background, free_scene=True, nuisance=nu, **model
    )
    try:
        res = bound()
    except PeriscopeError as e:
        warnings.warn(f"pose_crb: not computed ({e})", UserWarning, stacklevel=2)
        return {"error": str(e)}
    cov = torch.linalg.inv(res.fisher[0, :3, :3])  # the translation, the rotation held fixed
    std = cov.diagonal().sqrt()
    out = {
        "std_m": std.tolist(),
        "noise_sigma_photo": sigma_photo.tolist(),
        "noise_sigma_model": sigma,
        "model": {
            "scene": list(scene_res),
            "wall": list(wall_res),
            "background": background,
            "gain": L.gain,
            "width": width,
        },
        "model_floor": floor.tolist(),
        "noise_sigma_fit": sigma_fit.tolist(),
        "fit_chi2": chi2.tolist(),
        "seconds": time.perf_counter() - t0,
    }
    if test is not None:
        out["gain_test"] = {
            "delta_chi2": test.delta.tolist(),
            "dof": test.dof,
            "p_value": test.p_value,
            "range": test.range.tolist(),
            "range_se": test.range_se.tolist(),
        }
        p, span = test.p_value, test.resolved_range()
        if (p < GAIN_TEST_P_WARNING and span > GAIN_WARNING_RANGE) or _gain_matters(p, span):
            terms, span = photo.shape[1] * test.dof, 100 * span
            message = (
                f"photometry: a smooth wall gain explains significantly more of the photo at the "
                f"estimate (chi-square drop {float(test.delta.sum()):.0f} for {terms} terms, p = "
                f"{test.p_value:.1g}, a gain varying by {span:.1f} %): lens vignetting or an uneven "
                "wall that the model reads as occluder position (divide the camera's flat field out, "
                "photo.flat, or fit the gain, localize.gain: 2), room light that the model lacks "
                "(subtract an ambient frame, photo.ambient), a scene that emits with another "
                "angular profile than model.emitter (a monitor; localize.emitter_fit lists profiles "
                "to try), an occluder turned from its modelled orientation (a card a few degrees off "
                "parallel to the wall; occluder.rotation), or an estimate off the truth, which leaves "
                "such a residual too"
            )
            _warn(out, "photometry_warning", message)
    if float(chi2.max()) > FIT_CHI2_WARNING:
        worst = float(chi2.max())
        message = (
            f"pose_crb: the model explains the photo only to {math.sqrt(worst):.1f} x the noise per "
            f"pixel (reduced chi-square {worst:.3g} at the estimate): it misses structure in the photo "
            "(geometry, occluder, emitter profile, unmodelled light), so the estimate and its bound "
            "are suspect"
        )
        _warn(out, "fit_warning", message)
    if float(std.max()) > POSE_CRB_WARNING_M:
        # with hops the refinement scored the estimate's neighbours on this model and photo already
        near = ctx["refine"].get("neighbours") if frame is None else None
        _placement(out, std, photo, g, occ, pose, dict(method=method, gain=L.gain, **fit), bound, near)
    return out


def _placement(out, std, photo, g, occ, pose, score: dict, bound, near: dict | None = None) -> None:
    """The bound ``std`` leaves the scene's placement free, so it warns under any free background:
    whether the photo pins the placement is told by the estimate's lattice neighbours
    (:func:`~torchperiscope.localization.shift_neighbours` with the estimate's ``score`` options,
    on its model ``g``). Where one scores within ``SHIFT_DEFICIT_WARNING`` of the estimate, it
    warns that the pose is uncertain by that much; where none does, the scene's lit edges fix its
    placement, and the bound with the placement known (``bound(shift=False)``, ``std_placed_m``)
    is what warns, if anything. ``near``: those neighbours' ``offsets_m`` and ``deficit``, scored
    already (the refinement's hops), else they are scored here."""
    from .localization import shift_neighbours

    if near is None:
        offsets, deficit = shift_neighbours(photo, g, occ, pose, **score)
        near = {"offsets_m": offsets[0].tolist(), "deficit": deficit[0].tolist()}
    j = min(range(len(near["deficit"])), key=near["deficit"].__getitem__)
    worst, off = near["deficit"][j], [1e3 * v for v in near["offsets_m"][j]]
    out["shift_neighbours"] = near
    background, gain = score["background"], score["gain"]
    bg = f", a degree-{background} ambient background" if background else ""
    bg += f", a degree-{gain} wall gain" if gain is not None else ""
    hint = "; an ambient frame (photo.ambient) removes the background instead" if background else ""
    sd = " / ".join(f"{1e3 * v:.1f}" for v in std.tolist())
    if worst < SHIFT_DEFICIT_WARNING:
        than = f"only {worst:.1f} log units lower" if worst >= 0 else f"{-worst:.1f} log units higher"
        message = (
            f"pose_crb: the photo bounds the occluder position only to {sd} mm (x / y / z, 1 sd; "
            f"Cramér–Rao bound with the scene, its placement{bg} unknown), and the pose "
            f"{off[0]:+.1f} / {off[2]:+.1f} mm away in x / z, whose shadows are those of the scene "
            f"shifted by one patch, scores {than} than the estimate: the scene is too dark at its "
            f"rectangle's edges to fix its placement, and the estimate may be off by that much{hint}"
        )
        _warn(out, "warning", message)
        return
    known = torch.linalg.inv(bound(shift=False).fisher[0, :3, :3]).diagonal().sqrt()
    out["std_placed_m"] = known.tolist()
    if float(known.max()) > POSE_CRB_WARNING_M:
        sd = " / ".join(f"{1e3 * v:.1f}" for v in known.tolist())
        message = (
            f"pose_crb: the photo bounds the occluder position only to {sd} mm (x / y / z, 1 sd; "
            f"Cramér–Rao bound with the scene{bg} unknown, its placement fixed by its lit edges): the "
            f"estimate may be off by that much{hint}"
        )
        _warn(out, "warning", message)


def _stage_report(ctx) -> dict:
    cfg: Config = ctx["cfg"]
    from . import plotting
    from .runner import atomic_open

    run = ctx["run"]
    geom = build_geometry(cfg)
    scene = ctx["refine"]["scene"]
    with atomic_open(run.root / "scene.npy", "wb") as fh:
        np.save(fh, scene.numpy().astype(np.float32))
    plotting.save_png(run.root / "scene.png", scene)
    ev = ctx["evaluate"]
    poly = ev["cfov_polygon"].numpy() if analysis_on(cfg) else None
    figs = {"photo": plotting.figure_photo(ctx["photo"]["photo"], geom.wall, ctx["photo"]["valid"][0])}
    scenes = {"reconstruction (TV)": scene}
    if "truth_at_resolution" in ev:
        scenes = {
            "ground truth": ev["truth_at_resolution"],
            **scenes,
            "least squares": ev["baseline_least_squares"],
            "Tikhonov (best λ)": ev["baseline_tikhonov"],
        }
    figs["reconstruction"] = plotting.figure_reconstruction(scenes, geom, poly)
    curves = {"reconstruct": ctx["reconstruct"]["objective"]}
    figs["solver"] = plotting.figure_curves(curves)
    if "loss" in ctx["refine"]:
        loss = ctx["refine"]["loss"].numpy()
        label = f"-score ({cfg.refine.method or cfg.localize.method})"
        steps = ctx["refine"]["step_width"].tolist()  # each width's model: a block of its own
        blocks = [(i + 1, f"{w:g} px") for i, w in enumerate(steps) if not i or w != steps[i - 1]]
        firsts = [f - 1 for f, _ in blocks]
        first = np.repeat(firsts, np.diff([*firsts, len(loss)]))  # each step's block start
        figs["refine"] = plotting.figure_curves(
            {label: loss - loss[first]},
            xlabel="evaluation (soft width)",
            ylabel="objective - its width's start",
            logy=False,
            sections=blocks,
        )
        traj = ctx["refine"]["trajectory"].numpy()
        tp = ctx["photo"].get("true_position")
        curves = (
            {"|error| [mm]": 1e3 * np.linalg.norm(traj - np.asarray(tp), axis=1)}
            if tp
            else {f"{k} - start [mm]": 1e3 * (traj[:, i] - traj[0, i]) for i, k in enumerate("xyz")}
        )
        figs["refine_pose"] = plotting.figure_curves(
            curves, xlabel="evaluation (soft width)", ylabel="mm", logy=False, sections=blocks
        )
    if "score_map" in ctx["localize"]:
        ax = ctx["localize"]["score_axes"]
        sm = ctx["localize"]["score_map"].numpy()
        ext = plotting.centre_extent(ax[0], ax[1])
        tp = ctx["photo"].get("true_position")
        figs["score_map"] = plotting.figure_score_map(
            sm, ext, truth=tp[:2] if tp else None, estimate=ctx["localize"]["position"][:2]
        )
    if "emitter_check" in ev:
        fit = ctx["emitter"]
        figs["emitter_fit"] = plotting.figure_emitter_scan(
            fit["emitters"], ev["emitter_check"]["scores"], fit["emitter"]
        )
    if "crb_occluded" in ev:
        g = build_geometry(cfg, scene=cfg.analysis.crb_resolution)
        figs["crb"] = plotting.figure_crb(
            {"CRB, occluder": ev["crb_occluded"], "CRB, no occluder": ev["crb_unoccluded"]}, g, poly
        )
    return {**{f"figure_{k}": v for k, v in figs.items()}, "scene_path": str(run.root / "scene.npy")}


def analysis_on(cfg: Config) -> bool:
    return cfg.analysis.cfov


def _summary(ctx) -> dict:
    ev = ctx["evaluate"]
    return {
        "occluder_position": ctx["refine"]["position"],
        "scene_path": ctx["report"]["scene_path"],
        "scene_shape": list(ctx["refine"]["scene"].shape),
        "metrics": ev.get("metrics", {}),
        "photo": ctx["photo"]["meta"],
        "pose_crb": ev.get("pose_crb"),
        **({"pose_check": ev["pose_check"]} if "pose_check" in ev else {}),
        **_emitter_summary(ctx),
        "localization": {k: v for k, v in ctx["localize"].items() if k not in ("score_map", "score_axes")},
        "refinement": {k: v for k, v in ctx["refine"].items() if k in _REFINEMENT_KEYS},
        "report": str(ctx["run"].root),
    }


def _emitter_summary(ctx) -> dict:
    """result.json's ``emitter_fit``: the emitter stage's choice and its scores, and the check at
    the estimate (``at_estimate``); {} without ``localize.emitter_fit``."""
    fit = ctx.get("emitter") or {}
    if not fit:
        return {}
    keep = {k: v for k, v in fit.items() if k not in ("search", "search_score_map")}
    return {"emitter_fit": {**keep, "at_estimate": ctx["evaluate"].get("emitter_check")}}


_REFINEMENT_KEYS = (  # what result.json keeps of the refinement stage
    "refined",
    "seconds",
    "starts",
    "chosen_start",
    "ambiguity_m",
    "hops",
    "neighbours",
    "wall_gain",
    "ambient_drift",
)


# -------------------------------------------------------------------------------------- entry points
_STAGES = [
    ("photo", _stage_photo, ("scene", "wall", "occluder", "photo", "model.emitter", "simulate")),
    ("emitter", _stage_emitter, ("scene", "wall", "occluder", "photo", "model", "localize")),
    ("localize", _stage_localize, ("scene", "wall", "occluder", "photo", "model", "localize")),
    ("reconstruct", _stage_reconstruct, ("scene", "model", "solver")),
    ("refine", _stage_refine, ("model", "refine", "solver")),
    ("evaluate", _stage_evaluate, ("analysis",)),
    ("report", _stage_report, None),
]


# localize.emitter_fit: warn when, at the run's estimate, another listed emitter profile beats the
# run's by more than this many log units (as SHIFT_DEFICIT_WARNING: noise and a model error as large
# make such a lead a chance of 1e-3; profiles differ by thousands, README *Fitting the emitter profile*)
EMITTER_WARNING = SHIFT_DEFICIT_WARNING

# the gain mode's refinement step (experiments/mismatch.py): without the falloff's information its
# coarse models are biased in depth, so a start may move farther per width
GAIN_MODE_MAX_STEP = 0.04


def with_gain(cfg: Config, degree: int) -> Config:
    """``cfg`` localizing with a free degree-``degree`` wall gain (``localize.gain``), its
    refinement's ``max_step`` raised to at least ``GAIN_MODE_MAX_STEP`` m as the gain mode needs."""
    from dataclasses import replace

    R = cfg.refine
    return replace(
        cfg,
        localize=replace(cfg.localize, gain=int(degree), gain_fallback=None),
        refine=replace(R, max_step=max(R.max_step, GAIN_MODE_MAX_STEP)),
    )


def _run_stages(cfg: Config, out_dir: Path) -> dict:
    from .runner import Runner, Stage

    def wrap(fn):
        def stage(ctx):  # after the emitter stage, the model has the profile it chose
            chosen = (ctx.get("emitter") or {}).get("emitter")
            ctx["cfg"] = cfg if chosen is None else with_emitter(cfg, chosen)
            return fn(ctx)

        return stage

    stages = [Stage(name, wrap(fn), deps) for name, fn, deps in _STAGES]
    return Runner(Path(out_dir), stages, cfg.to_dict(), summarize=_summary, code=_source_hash()).run()


def with_emitter(cfg: Config, emitter) -> Config:
    """``cfg`` with the scene's emitter profile ``model.emitter`` = ``emitter``; a simulated photo
    keeps the profile it was rendered with (``simulate.emitter``)."""
    from dataclasses import replace

    sim = cfg.simulate
    if sim is not None and sim.emitter is None:
        sim = replace(sim, emitter=cfg.model.emitter)
    e = tuple(float(v) for v in emitter)
    return replace(cfg, model=replace(cfg.model, emitter=e), simulate=sim)


def run(cfg: Config, out_dir: Path) -> dict:
    """Run every stage of ``cfg`` into ``out_dir`` (resumable); returns ``result.json``'s content.

    With ``localize.gain_fallback`` (a degree) the photometry is trusted first; when the run's gain
    test (``pose_crb.gain_test``) rejects it at the estimate (p below ``GAIN_FALLBACK_P``) *and* the
    fitted gain varies by more than ``GAIN_FALLBACK_RANGE`` over the wall, resolved (beyond
    ``analysis.RESOLVED_RANGE`` times what noise alone makes of it, ``range_se``), the whole run is
    repeated with that wall gain (:func:`with_gain`) into ``out_dir/gain``, and that result is
    returned. Both ``result.json`` files then carry ``photometry_fallback``: the test, the trusted
    estimate and where each run is. (Significance alone is not enough: at high SNR the model's own
    discretization leaves a smooth residual that the test calls significant, a gain of ~1 %.)"""
    result = _run_stages(cfg, out_dir)
    degree = cfg.localize.gain_fallback
    test = (result.get("pose_crb") or {}).get("gain_test") or {}
    from .analysis import resolved_range

    ranges = test.get("range") or []
    p, span = test.get("p_value"), resolved_range(ranges, test.get("range_se", [0.0] * len(ranges)))
    gain_dir = Path(out_dir) / "gain"
    if degree is None or p is None or not _gain_matters(p, span):
        from .runner import RunFolder

        if gain_dir.is_dir() and RunFolder(gain_dir).is_run_folder():  # an earlier run's fallback
            shutil.rmtree(gain_dir)
        return result
    warnings.warn(
        f"photometry: the gain test rejects the trusted photometry at the estimate (p = {p:.1g}, a "
        f"gain varying by {100 * span:.0f} %); localizing again with a free degree-{degree} wall gain "
        f"(localize.gain_fallback) in {gain_dir}",
        UserWarning,
        stacklevel=2,
    )
    fallback = _run_stages(with_gain(cfg, degree), gain_dir)
    note = {
        "p_value": p,
        "range": span,
        "degree": int(degree),
        "kept": "gain",
        "trusted": {"occluder_position": result["occluder_position"], "report": result["report"]},
        "gain": {"occluder_position": fallback["occluder_position"], "report": fallback["report"]},
    }
    from .runner import RunFolder

    for res, path in ((result, Path(out_dir)), (fallback, gain_dir)):
        res["photometry_fallback"] = note
        folder = RunFolder(path)
        folder.write_json(folder.result_path, res)
    return fallback


def _source_hash() -> str:
    """SHA-256 of the package's Python source (its files in name order): a run folder resumes
    only the stages that this exact code wrote."""
    h = hashlib.sha256()
    for path in sorted(Path(__file__).parent.glob("*.py")):
        h.update(path.name.encode() + b"\0" + path.read_bytes())
    return h.hexdigest()


def reconstruct(photo_path: Path, cfg: Config, out_dir: Path) -> dict:
    """Recover from a photograph: ``run`` without simulation, ``photo.path`` = ``photo_path``."""
    d = cfg.to_dict()
    d["simulate"] = None
    d["photo"]["path"] = str(photo_path)
    return run(Config.from_dict(d), out_dir)


def simulate(cfg: Config, scene_path: Path, out_path: Path) -> dict:
    """Simulate a photo of ``cfg`` (its ``simulate`` section, scene from ``scene_path``) to ``.npy``
    (H, W, 3) float32, linear, row 0 = top of the FOV, column 0 = smallest x."""
    from .runner import atomic_open

    if Path(out_path).suffix.lower() != ".npy":
        raise PeriscopeError(f"--out: the simulated photo is written as .npy, got {out_path}")
    if Path(out_path).is_dir():
        raise PeriscopeError(f"--out: {out_path} is a directory; expected the .npy file to write")
    d = cfg.to_dict()
    d["simulate"] = {**(d.get("simulate") or {}), "scene": str(scene_path)}
    c = Config.from_dict(d)
    out = _stage_photo({"cfg": c})
    out_path = Path(out_path)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_open(out_path, "wb") as fh:
        np.save(fh, out["photo"].permute(1, 2, 0).numpy().astype(np.float32))
    return {"report": str(out_path), "photo_path": str(out_path), "meta": out["meta"]}


def crb(cfg: Config, out_dir: Path) -> dict:
    """Cramér–Rao maps (with and without the occluder) and CFOV at ``analysis.crb_resolution``."""
    from . import plotting
    from .analysis import crb_map
    from .runner import RunFolder, atomic_open

    out_dir = Path(out_dir)
    folder = RunFolder(out_dir)
    folder.prepare()
    g = build_geometry(cfg, scene=cfg.analysis.crb_resolution)
    cm = crb_map(
        g,
        build_occluder(cfg),
        pose_tensor(cfg, cfg.occluder.position),
        sigma=cfg.analysis.noise_sigma,
        **_transport_kw(cfg),
    )
    fig = plotting.figure_crb(
        {"CRB, occluder": cm.occluded[0], "CRB, no occluder": cm.unoccluded[0]}, g, cm.polygon[0]
    )
    fig.savefig(out_dir / "crb.png", dpi=120)
    summary = json_ready(cm.summary()[0], default=str)
    with atomic_open(out_dir / "crb.npz", "wb") as fh:
        np.savez(
            fh, occluded=cm.occluded[0].numpy(), unoccluded=cm.unoccluded[0].numpy(), cfov=cm.cfov[0].numpy()
        )
    folder.write_json(folder.result_path, {"crb": summary, "figure": str(out_dir / "crb.png")})
    return {"report": str(out_dir / "result.json"), "summary": summary}
