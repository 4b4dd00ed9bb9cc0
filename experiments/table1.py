"""The paper's Table 1: occluder localization and refinement in the synthetic setup (Section 5.1).

A 0.05 m card at (0.52, 0.57, 0.30) in the D11 geometry, a 100 x 100 ground-truth scene, the
1008^2 photograph simulated with 8 x 8 sources per ground-truth pixel (the inversion uses 2 x 2 to
4 x 4 on coarser scenes), 45 dB, binned to 126^2. For each search setup, the whole pipeline
(`torchperiscope run`) is run with the scene recovered at 50^2, 40^2 and 25^2: localization
error, error after refinement, PSNR / SSIM of the reconstruction at the localization-only and the
refined pose, and seconds per stage. Setups:

* ``published box``: the published coarse search box x [0.1, 0.6], y [0.1, 0.6], z [0, 0.3];
* ``12 cm box``: ``configs/paper_synthetic.yaml`` as shipped (truth between grid points);
* ``offset, SBR 1``: ``configs/ambient.yaml`` (ambient light at SBR 1), a 10 cm box whose centre
  is 2 cm from the truth;
* ``offset, SBR 1, ambient frame``: the same photo minus an ambient frame (the lamps alone, their
  own noise), ``configs/ambient_frame.yaml`` (the dark-room settings), the same box.

Run:  python experiments/table1.py [--quick]   (--quick: 50^2 only)
Writes results/table1.json and results/table1.png.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
from _common import RESULTS, machine, print_table, stage_rows, write_json

from torchperiscope.config import load_config
from torchperiscope.localization import localize, refine
from torchperiscope.pipeline import (
    build_geometry,
    build_occluder,
    localize_options,
    refine_options,
    run,
    search_box,
    simulate_from_config,
)

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
TRUTH = np.array([0.52, 0.57, 0.30])
PAPER = {50: 8.7, 40: 14.4, 25: 17.2}  # the published localization errors (mm), Table 1
OFFSET = np.array([0.0115, -0.0115, 0.0115])  # |offset| = 2.0 cm


def _box(centre, half):
    return (
        "{"
        + ", ".join(f"{k}: [{c - half:.4f}, {c + half:.4f}]" for k, c in zip("xyz", centre, strict=True))
        + "}"
    )


SETUPS = {
    "published box": (
        "paper_synthetic.yaml",
        [
            "occluder.search={x: [0.1, 0.6], y: [0.1, 0.6], z: [0.0, 0.3]}",
            "localize.grid=[9, 9, 9]",
            "localize.widths=[3.0, 3.0, 1.5, 0.75]",
        ],
    ),
    "12 cm box": ("paper_synthetic.yaml", []),
    "offset, SBR 1": ("ambient.yaml", [f"occluder.search={_box(TRUTH + OFFSET, 0.05)}"]),
    "offset, SBR 1, ambient frame": ("ambient_frame.yaml", [f"occluder.search={_box(TRUTH + OFFSET, 0.05)}"]),
}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="50 x 50 only")
    args = ap.parse_args()
    sizes = [50] if args.quick else [50, 40, 25]
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for name, (config, overrides) in SETUPS.items():
            for n in sizes:
                cfg = load_config(
                    CONFIGS / config, [*overrides, f"scene.resolution=[{n}, {n}]", "analysis.cfov=false"]
                )
                t0 = time.perf_counter()
                res = run(cfg, Path(tmp) / f"{name}-{n}".replace(" ", "_").replace(",", ""))
                wall = time.perf_counter() - t0
                m, tm = res["metrics"], res["timings"]
                rows.append(
                    dict(
                        setup=name,
                        n=n,
                        loc_mm=1e3 * m["localization_error_m"],
                        refined_mm=1e3 * m["occluder_error_m"],
                        paper_mm=PAPER[n] if name == "published box" else float("nan"),
                        psnr_loc=m["localization_only"]["psnr"],
                        psnr_ref=m["psnr"],
                        ssim_loc=m["localization_only"]["ssim"],
                        ssim_ref=m["ssim"],
                        t_localize=tm["localize"],
                        t_refine_pose=res["refinement"].get("seconds", {}).get("pose", float("nan")),
                        t_total=wall,
                        position=res["occluder_position"],
                    )
                )
                print(
                    f"{name} {n}^2: {rows[-1]['loc_mm']:.1f} mm -> {rows[-1]['refined_mm']:.1f} mm, "
                    f"PSNR {rows[-1]['psnr_loc']:.2f} -> {rows[-1]['psnr_ref']:.2f} dB ({wall:.0f} s)",
                    flush=True,
                )
    cols = [
        "setup",
        "n",
        "loc_mm",
        "refined_mm",
        "paper_mm",
        "psnr_loc",
        "psnr_ref",
        "ssim_ref",
        "t_localize",
        "t_refine_pose",
        "t_total",
    ]
    print(f"\nTable 1 ({machine()})")
    print_table(rows, cols, {c: ".2f" for c in cols[2:]})
    stages = _stages()
    print("\nPer stage, configs/paper_synthetic.yaml (tensor API: localize + refine)")
    print_table(
        stages,
        ["stage", "model", "evaluations", "seconds", "error_mm"],
        {"seconds": ".2f", "error_mm": ".2f"},
    )
    write_json("table1.json", dict(rows=rows, stages=stages, truth=TRUTH.tolist(), paper_mm=PAPER))
    _plot(rows)


def _stages() -> list[dict]:
    """Time and error after each search stage and each refinement width (the default config's photo)."""
    cfg = load_config(CONFIGS / "paper_synthetic.yaml")
    g, occ = build_geometry(cfg), build_occluder(cfg)
    sim, _, _ = simulate_from_config(cfg)
    loc = localize(sim.photo, g, occ, search_box(cfg), **localize_options(cfg))
    err = lambda p: 1e3 * float(np.linalg.norm(np.asarray(p, dtype=float).ravel()[:3] - TRUTH))  # noqa: E731
    ref = refine(sim.photo, g, occ, loc.position, **refine_options(cfg))
    return stage_rows(loc, ref, cfg.refine, err)


def _plot(rows) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 2, figsize=(10, 3.6))
    setups = list(dict.fromkeys(r["setup"] for r in rows))
    sizes = sorted({r["n"] for r in rows}, reverse=True)
    w = 0.8 / (2 * len(setups) + 1)
    for i, n in enumerate(sizes):
        for j, s in enumerate(setups):
            r = next((r for r in rows if r["n"] == n and r["setup"] == s), None)
            if r is None:
                continue
            ax[0].bar(
                i + (2 * j) * w,
                r["loc_mm"],
                w,
                color=f"C{j}",
                alpha=0.45,
                label=f"{s}: localized" if i == 0 else None,
            )
            ax[0].bar(
                i + (2 * j + 1) * w,
                r["refined_mm"],
                w,
                color=f"C{j}",
                label=f"{s}: refined" if i == 0 else None,
            )
            ax[1].plot(
                [r["psnr_loc"], r["psnr_ref"]],
                [i + j * w] * 2,
                "-o",
                color=f"C{j}",
                label=s if i == 0 else None,
            )
        if n in PAPER:
            ax[0].bar(
                i + 2 * len(setups) * w, PAPER[n], w, color="k", alpha=0.3, label="paper" if i == 0 else None
            )
    ax[0].set_xticks(np.arange(len(sizes)) + 0.4, [f"{n}$^2$" for n in sizes])
    ax[0].set_ylabel("occluder error [mm]")
    ax[0].axhline(3, color="k", lw=0.6, ls=":")
    ax[0].legend(fontsize=7)
    ax[1].set_yticks(np.arange(len(sizes)) + 0.1, [f"{n}$^2$" for n in sizes])
    ax[1].set_xlabel("PSNR [dB]: localization only -> refined")
    ax[1].legend(fontsize=7)
    fig.suptitle("Table 1: localization and refinement (synthetic, 45 dB)", fontsize=10)
    fig.tight_layout()
    RESULTS.mkdir(parents=True, exist_ok=True)
    fig.savefig(RESULTS / "table1.png", dpi=120)


if __name__ == "__main__":
    main()
