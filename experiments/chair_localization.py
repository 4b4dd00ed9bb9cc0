"""The "Chair" setup, simulated: localize and refine the 12-plate cardboard chair (issue 4).

configs/chair.yaml: the D11 monitor and depth, FOV x [0.543, 0.944], z [0.064, 0.465], the chair's
reference point (the seat's front-left corner) at (0.52, 0.60, 0.23), the LCD emitter profile
cos^1 x cos^18. The photo is simulated on a finer model than any the inversion uses (as
experiments/table1.py does for the card): a ``--truth``^2 ground truth (builtin:shapes) with
``--sources`` x ``--sources`` point sources per truth pixel, hard visibility on a ``--fine-wall``^2
wall area-binned to 126^2, 45 dB. Then :func:`~torchperiscope.localization.localize` and
:func:`~torchperiscope.localization.refine` with configs/chair.yaml's ``localize`` / ``refine``
settings (the pipeline's calls); error after each search stage and each refinement width.

Run:  python experiments/chair_localization.py [--quick]   (--quick: a coarser simulation)
Writes results/chair_localization.json and results/chair_localization.png (``--seed N`` > 0, another
noise realization: results/chair_localization_seedN.*).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import torch
from _common import RESULTS, machine, print_table, stage_rows, write_json

from torchperiscope.config import load_config
from torchperiscope.localization import localize, refine
from torchperiscope.pipeline import (
    build_geometry,
    build_occluder,
    localize_options,
    pose_tensor,
    refine_options,
    search_box,
)
from torchperiscope.simulate import builtin_scene, simulate_photo

CONFIG = Path(__file__).resolve().parents[1] / "configs" / "chair.yaml"


def simulate(cfg, truth: int, sources: int, fine_wall: int, seed: int = 0):
    """The simulated photo (1, 3, 126, 126) and the seconds it took."""
    occ = build_occluder(cfg)
    g = build_geometry(cfg, scene=(truth, truth))
    t = time.perf_counter()
    sim = simulate_photo(
        builtin_scene("shapes", (truth, truth))[None],
        g,
        occ,
        pose_tensor(cfg, cfg.occluder.position, torch.float64),
        photo_resolution=(fine_wall, fine_wall),
        quadrature=sources,
        emitter=cfg.model.emitter,
        snr_db=45.0,
        generator=torch.Generator().manual_seed(seed),
    )
    return sim.photo, time.perf_counter() - t


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--truth", type=int, default=64, help="ground-truth scene pixels per axis")
    ap.add_argument("--sources", type=int, default=4, help="sources per truth pixel per axis")
    ap.add_argument(
        "--fine-wall", type=int, default=252, help="simulated wall pixels per axis (binned to 126)"
    )
    ap.add_argument("--quick", action="store_true", help="a 32^2 truth, 4 x 4 sources, 252^2 wall")
    ap.add_argument("--set", nargs="*", default=[], help="config overrides, e.g. localize.grid=[7,7,7]")
    ap.add_argument("--threads", type=int, default=None, help="torch threads (1 on a shared machine)")
    ap.add_argument("--seed", type=int, default=0, help="noise seed of the simulated photo")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.quick:
        args.truth, args.sources, args.fine_wall = 32, 4, 252
    cfg = load_config(CONFIG, args.set)
    R = cfg.refine
    truth = np.asarray(cfg.occluder.position, dtype=float)
    err = lambda p: 1e3 * float(np.linalg.norm(np.asarray(p, dtype=float).ravel()[:3] - truth))  # noqa: E731

    photo, t_sim = simulate(cfg, args.truth, args.sources, args.fine_wall, args.seed)
    name = "chair_localization" + (f"_seed{args.seed}" if args.seed else "")
    print(
        f"simulated {args.truth}^2 x {args.sources}^2 sources -> {args.fine_wall}^2 -> 126^2 ({t_sim:.0f} s)"
    )
    g, occ = build_geometry(cfg), build_occluder(cfg)
    loc = localize(photo, g, occ, search_box(cfg), verbose=True, **localize_options(cfg))
    ref = refine(photo, g, occ, loc.position, verbose=True, **refine_options(cfg))
    rows = stage_rows(loc, ref, R, err)
    rows[len(loc.stages) - 1]["error_mm"] = err(loc.position[0])  # the last stage's interpolated estimate
    total = sum(r["seconds"] for r in rows)
    print(f"\nChair, simulated ({machine()}); localize + refine {total:.1f} s, simulation {t_sim:.1f} s")
    print_table(
        rows, ["stage", "model", "evaluations", "seconds", "error_mm"], {"seconds": ".2f", "error_mm": ".2f"}
    )
    write_json(
        f"{name}.json",
        dict(
            simulation=dict(
                truth=args.truth,
                sources=args.sources,
                fine_wall=args.fine_wall,
                snr_db=45.0,
                emitter=list(cfg.model.emitter),
                seconds=t_sim,
                seed=args.seed,
            ),
            overrides=args.set,
            truth=truth.tolist(),
            localized=[float(v) for v in loc.position[0]],
            refined=[float(v) for v in ref.position[0, :3]],
            contrast=float(loc.contrast[0]),
            stages=rows,
            seconds=total,
            refine_trajectory_mm=[err(p) for p in ref.history["position"][:, 0]],
        ),
    )
    _plot(photo, loc, ref, rows, truth, err, name)


def _plot(photo, loc, ref, rows, truth, err, name: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 3, figsize=(12, 3.8))
    img = photo[0].permute(1, 2, 0).numpy()
    ax[0].imshow(np.clip(img / np.percentile(img, 99.5), 0, 1))
    ax[0].set_title("simulated photo (126$^2$, 45 dB)", fontsize=9)
    ax[0].axis("off")
    xs, ys, _ = (a.numpy() for a in loc.score_axes)
    smap = loc.score_map[0].numpy()
    ax[1].imshow(smap.T, origin="lower", extent=(xs[0], xs[-1], ys[0], ys[-1]), aspect="auto", cmap="viridis")
    ax[1].plot(truth[0], truth[1], "r+", ms=12, label="truth")
    ax[1].plot(float(ref.position[0, 0]), float(ref.position[0, 1]), "wx", ms=8, label="refined")
    ax[1].set_xlabel("x [m]")
    ax[1].set_ylabel("y [m]")
    ax[1].set_title("first-grid score (max over z)", fontsize=9)
    ax[1].legend(fontsize=7)
    t = np.cumsum([r["seconds"] for r in rows])
    ax[2].semilogy(t, [r["error_mm"] for r in rows], "o-")
    for r, ti in zip(rows, t, strict=True):
        ax[2].annotate(r["stage"], (ti, r["error_mm"]), fontsize=7, xytext=(3, 3), textcoords="offset points")
    ax[2].axhline(5, color="k", lw=0.6, ls=":")
    ax[2].set_xlabel("cumulative seconds")
    ax[2].set_ylabel("error [mm]")
    ax[2].set_title(
        f"chair: {err(loc.position[0]):.1f} mm localized, {err(ref.position[0]):.1f} mm refined", fontsize=9
    )
    fig.tight_layout()
    RESULTS.mkdir(parents=True, exist_ok=True)
    fig.savefig(RESULTS / f"{name}.png", dpi=120)


if __name__ == "__main__":
    main()
