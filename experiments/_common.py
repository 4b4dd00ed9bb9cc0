"""Helpers shared by the experiment scripts: timing, machine description, result files."""

from __future__ import annotations

import json
import os
import platform
import statistics
import time
from pathlib import Path

import torch

from torchperiscope.runner import json_ready

RESULTS = Path(__file__).resolve().parent / "results"


def machine() -> str:
    """One line naming the machine the numbers were measured on."""
    return (
        f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
        f"torch {torch.__version__} ({torch.get_num_threads()} threads)"
    )


def median_time(fn, repeats: int = 5, warmup: int = 1) -> tuple[float, object]:
    """Median wall time of ``fn()`` over ``repeats`` calls (after ``warmup``), and its last result."""
    out = None
    for _ in range(warmup):
        out = fn()
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times), out


def write_json(name: str, data: dict, out: Path = RESULTS) -> Path:
    out.mkdir(parents=True, exist_ok=True)
    path = out / name
    tmp = path.with_suffix(".tmp")
    # strict JSON: a non-finite number (no ambiguity, an infinite bound) is written as null
    plain = json_ready({"machine": machine(), **data}, name, default=float)
    tmp.write_text(json.dumps(plain, indent=2, allow_nan=False))
    os.replace(tmp, path)
    return path


def print_table(rows: list[dict], cols: list[str], fmt: dict | None = None) -> None:
    fmt = fmt or {}
    print(" | ".join(f"{c:>12}" for c in cols))
    for r in rows:
        print(
            " | ".join(
                f"{format(r[c], fmt.get(c, '')):>12}" if not isinstance(r[c], str) else f"{r[c]:>12}"
                for c in cols
            )
        )


def stage_rows(loc, ref, refine_cfg, err) -> list[dict]:
    """Time and error after each search stage of ``loc`` (:func:`~torchperiscope.localization.localize`)
    and each refinement width of ``ref`` (:func:`~torchperiscope.localization.refine`, run with the
    widths and models of ``refine_cfg``); ``err(pose) -> mm``."""
    rows = [
        dict(
            stage=f"search {k}",
            model=f"{st['scene'][0]}^2 x {st['wall'][0]}^2, w {st['width']:g}",
            evaluations=st["candidates"],
            seconds=st["seconds"],
            error_mm=err(st["best"][0]),
        )
        for k, st in enumerate(loc.stages)
    ]
    R = refine_cfg
    widths = ref.history["width"].tolist()
    for wd, ms, mw in zip(R.widths, R.scene_resolutions, R.wall_resolutions, strict=True):
        mine = [i for i, v in enumerate(widths) if v == wd]
        rows.append(
            dict(
                stage=f"refine w {wd:g}",
                model=f"{ms[0]}^2 x {mw[0]}^2",
                evaluations=len(mine),
                seconds=ref.timings[f"width {wd:g}"],
                error_mm=err(ref.history["position"][mine[-1], 0]),
            )
        )
    return rows


def simulate_localize_refine(cfg) -> dict:
    """Simulate ``cfg``'s photo, localize in its search box and refine, with ``cfg``'s options
    (tensor API, warnings silenced). Returns ``loc`` / ``ref`` (the results), ``sim``, ``truth``
    (3,), ``err`` (pose -> mm from the truth), ``loc_mm``, ``refined_mm``, ``t_localize``,
    ``t_refine`` (s)."""
    import warnings

    import numpy as np

    from torchperiscope.localization import localize, refine
    from torchperiscope.pipeline import (
        build_geometry,
        build_occluder,
        localize_options,
        refine_options,
        search_box,
        simulate_from_config,
    )

    g, occ = build_geometry(cfg), build_occluder(cfg)
    sim, _, truth = simulate_from_config(cfg)
    truth = np.asarray(truth, dtype=float)

    def err(pose) -> float:
        return 1e3 * float(np.linalg.norm(np.asarray(pose, dtype=float).ravel()[:3] - truth))

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        t0 = time.perf_counter()
        loc = localize(sim.photo, g, occ, search_box(cfg), **localize_options(cfg))
        t1 = time.perf_counter()
        ref = refine(sim.photo, g, occ, loc.position, **refine_options(cfg))
        t2 = time.perf_counter()
    return dict(
        loc=loc,
        ref=ref,
        sim=sim,
        truth=truth,
        err=err,
        loc_mm=err(loc.position[0]),
        refined_mm=err(ref.position[0]),
        t_localize=t1 - t0,
        t_refine=t2 - t1,
    )


def error_bars(cases: list[str], series: dict[str, list[float]], title: str, path: Path) -> None:
    """Grouped bars of the error after refinement (mm, log scale, the 5 mm line) per case, one
    colour per entry of ``series`` (name -> one value per case); saved to ``path``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    fig, ax = plt.subplots(figsize=(9, 3.8))
    step = 0.8 / len(series)
    for j, (name, vals) in enumerate(series.items()):
        ax.bar(np.arange(len(cases)) + step * j, vals, step, color=f"C{j}", label=name)
    ax.set_xticks(np.arange(len(cases)) + 0.4 - step / 2, cases, rotation=20, ha="right", fontsize=8)
    ax.set_yscale("log")
    ax.axhline(5, color="k", lw=0.6, ls=":")
    ax.set_ylabel("error after refinement (mm)")
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def finish_error_psnr(
    fig, ax, cases: list[str], offset: float, line_mm: float, name: str, rotation=25
) -> None:
    """Label a two-panel bar plot of refined occluder error (log axis, a dotted line at
    ``line_mm``) and PSNR per case (bars from ``offset`` on), and save it as results/``name``."""
    import numpy as np

    for a, title in zip(
        ax, ["occluder error after refinement (mm)", "reconstruction PSNR (dB)"], strict=True
    ):
        a.set_xticks(np.arange(len(cases)) + offset, cases, rotation=rotation, ha="right", fontsize=8)
        a.set_title(title, fontsize=9)
    ax[0].set_yscale("log")
    ax[0].axhline(line_mm, color="k", lw=0.6, ls=":")
    ax[0].legend(fontsize=8)
    fig.tight_layout()
    RESULTS.mkdir(parents=True, exist_ok=True)
    fig.savefig(RESULTS / name, dpi=120)


def reconstruct_recorded(photo_path: Path, config: Path, overrides: list[str], out: Path):
    """``torchperiscope reconstruct`` (pipeline.reconstruct) of a saved photo with ``config`` and
    ``overrides`` (its simulate section dropped, no CFOV), every warning recorded. Returns the
    result, the caught warnings, the wall seconds and the recovered scene (1, C, h, w) float64."""
    import warnings

    import numpy as np

    from torchperiscope.config import load_config
    from torchperiscope.pipeline import reconstruct

    cfg = load_config(config, [*overrides, "analysis.cfov=false", "simulate=null"])
    t0 = time.perf_counter()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        res = reconstruct(photo_path, cfg, out)
    wall = time.perf_counter() - t0
    return res, caught, wall, torch.from_numpy(np.load(res["scene_path"])).double()[None]
