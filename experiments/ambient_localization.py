"""Occluder localization under ambient light at SBR 1, over lamp layouts (issue 4's open target).

Table 1's card and photo (1008^2, 8 x 8 sources per pixel of the 100^2 truth, 45 dB, binned to
126^2) with ambient light from three random point lamps (``simulate.ambient_field``; the layout
and the noise follow ``simulate.seed``) at SBR 1, and the 10 cm search box whose centre is 2 cm
from the truth (as experiments/table1.py). Per layout and scoring setup: the localization error,
the error after refinement from that estimate, and the error after refinement from the *true*
pose (the refinement model's own bias). Setups:

* ``evidence, bg 2``: the evidence score with a free quadratic background, the 16^2 x 32^2
  search (configs/ambient.yaml before the profile score);
* ``profile, bg 6``: configs/ambient.yaml as shipped: the profile score (no Occam factor) and a
  free degree-6 background, the 16^2 x 63^2 search.

Run:  python experiments/ambient_localization.py [--seeds 0,1,2,3]
Writes results/ambient_localization.json and results/ambient_localization.png.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import torch
from _common import RESULTS, machine, print_table, write_json
from table1 import OFFSET, TRUTH, _box

from torchperiscope.config import load_config
from torchperiscope.localization import localize, refine
from torchperiscope.pipeline import (
    build_geometry,
    build_occluder,
    localize_options,
    refine_options,
    search_box,
    simulate_from_config,
)

CONFIG = Path(__file__).resolve().parents[1] / "configs" / "ambient.yaml"
BOX = _box(TRUTH + OFFSET, 0.05)  # Table 1's offset box: centre 2 cm from the truth
SETUPS = {
    "evidence, bg 2": [
        "localize.method=evidence",
        "localize.background=2",
        "localize.wall_resolution=[32, 32]",
        "refine.method=null",
        "refine.background=null",
    ],
    "profile, bg 6": [],
}


def _err(p) -> float:
    return 1e3 * float(np.linalg.norm(np.asarray(p, dtype=float).ravel()[:3] - TRUTH))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="0,1,2,3", help="lamp layouts (simulate.seed), comma-separated")
    args = ap.parse_args()
    seeds = [int(s) for s in args.seeds.split(",")]
    rows = []
    for seed in seeds:
        cfg = load_config(CONFIG, [f"occluder.search={BOX}", f"simulate.seed={seed}"])
        occ = build_occluder(cfg)
        sim, _, _ = simulate_from_config(cfg)
        for name, overrides in SETUPS.items():
            c = load_config(CONFIG, [f"occluder.search={BOX}", f"simulate.seed={seed}", *overrides])
            g = build_geometry(c)
            t0 = time.perf_counter()
            loc = localize(sim.photo, g, occ, search_box(c), **localize_options(c))
            t1 = time.perf_counter()
            ref = refine(sim.photo, g, occ, loc.position, **refine_options(c))
            t2 = time.perf_counter()
            own = refine(sim.photo, g, occ, torch.from_numpy(TRUTH[None].copy()), **refine_options(c))
            rows.append(
                dict(
                    seed=seed,
                    setup=name,
                    loc_mm=_err(loc.position),
                    refined_mm=_err(ref.position),
                    from_truth_mm=_err(own.position),
                    t_localize=t1 - t0,
                    t_refine=t2 - t1,
                    position=ref.position[0].tolist(),
                )
            )
            r = rows[-1]
            print(
                f"layout {seed}, {name}: localized {r['loc_mm']:.1f} mm, refined {r['refined_mm']:.1f} mm, "
                f"refined from the truth {r['from_truth_mm']:.1f} mm "
                f"({r['t_localize']:.0f} + {r['t_refine']:.0f} s)",
                flush=True,
            )
    cols = ["seed", "setup", "loc_mm", "refined_mm", "from_truth_mm", "t_localize", "t_refine"]
    print(f"\nSBR 1, box centre 2 cm off ({machine()})")
    print_table(rows, cols, {c: ".1f" for c in cols[2:]})
    for name in SETUPS:
        mine = [r for r in rows if r["setup"] == name]
        print(
            f"{name}: median refined {np.median([r['refined_mm'] for r in mine]):.1f} mm, "
            f"median from the truth {np.median([r['from_truth_mm'] for r in mine]):.1f} mm"
        )
    write_json("ambient_localization.json", dict(rows=rows, truth=TRUTH.tolist(), box=BOX, setups=SETUPS))
    _plot(rows, seeds)


def _plot(rows, seeds) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    keys = [
        ("loc_mm", "localized", 0.35),
        ("refined_mm", "refined", 1.0),
        ("from_truth_mm", "refined from the truth", 0.6),
    ]
    fig, ax = plt.subplots(figsize=(10, 3.6))
    n = len(SETUPS) * len(keys)
    w = 0.8 / n
    for j, name in enumerate(SETUPS):
        for k, (key, label, alpha) in enumerate(keys):
            vals = [next(r[key] for r in rows if r["seed"] == s and r["setup"] == name) for s in seeds]
            ax.bar(
                np.arange(len(seeds)) + (j * len(keys) + k) * w,
                vals,
                w,
                color=f"C{j}",
                alpha=alpha,
                label=f"{name}: {label}",
            )
    ax.axhline(5, color="k", lw=0.6, ls=":")
    ax.set_xticks(np.arange(len(seeds)) + 0.4 - w / 2, [f"layout {s}" for s in seeds])
    ax.set_ylabel("occluder error [mm]")
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    ax.set_title("SBR 1 (three random lamps), search box centre 2 cm off; target 5 mm", fontsize=9)
    fig.tight_layout()
    RESULTS.mkdir(parents=True, exist_ok=True)
    fig.savefig(RESULTS / "ambient_localization.png", dpi=120)


if __name__ == "__main__":
    main()
