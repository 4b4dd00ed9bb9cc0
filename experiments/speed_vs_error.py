"""Speed against error across the pipeline's knobs (the paper's synthetic setup, Section 5.1).

One knob at a time from ``configs/paper_synthetic.yaml``, through the whole pipeline
(`torchperiscope.pipeline.run`):

* reconstruction knobs, occluder known (``occluder.search=null``): wall resolution, sources per
  scene patch, scene resolution, TV-FISTA iterations, float32 / float64 -> seconds of the
  reconstruct stage, PSNR and SSIM against the truth;
* localization knobs (search box as shipped): first grid, search-model scene resolution and wall
  resolution, refinement on / off -> seconds of localize (+ refine pose), occluder error.

Run:  python experiments/speed_vs_error.py [--quick]
Writes results/speed_vs_error.json and results/speed_vs_error.png.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

from _common import RESULTS, machine, print_table, write_json

from torchperiscope.config import load_config
from torchperiscope.pipeline import run

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
KNOWN = ["occluder.search=null", "analysis.cfov=false"]

RECON = {
    "wall": [f"photo.resolution=[{n}, {n}]" for n in (63, 126, 252)],
    "quadrature": [f"model.quadrature={q}" for q in (1, 2, 4, 6)],
    "scene": [f"scene.resolution=[{n}, {n}]" for n in (25, 40, 50)],
    "iterations": [f"solver.iterations={k}" for k in (50, 100, 200, 500, 1100)],
    "dtype": ["model.dtype=float32", "model.dtype=float64"],
}
LOCAL = {
    "grid": [f"localize.grid=[{n}, {n}, {n}]" for n in (5, 7, 9)],
    "search scene": [f"localize.scene_resolution=[{n}, {n}]" for n in (12, 16, 24)],
    "search wall": [f"localize.wall_resolution=[{n}, {n}]" for n in (24, 32, 42)],
    "refine": ["refine.enabled=false", "refine.enabled=true"],
}


def _run(overrides, tmp, tag):
    cfg = load_config(CONFIGS / "paper_synthetic.yaml", overrides)
    return run(cfg, Path(tmp) / tag)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="two values per knob")
    args = ap.parse_args()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for knob, values in RECON.items():
            for i, ov in enumerate(values[:2] if args.quick else values):
                res = _run([*KNOWN, ov], tmp, f"r-{knob}-{i}")
                m = res["metrics"]
                rows.append(
                    dict(
                        part="reconstruct",
                        knob=knob,
                        value=ov.split("=", 1)[1],
                        seconds=res["timings"]["reconstruct"],
                        psnr=m["psnr"],
                        ssim=m["ssim"],
                        error_mm=float("nan"),
                    )
                )
                print(rows[-1], flush=True)
        for knob, values in LOCAL.items():
            for i, ov in enumerate(values[:2] if args.quick else values):
                res = _run(["analysis.cfov=false", ov], tmp, f"l-{knob}-{i}")
                m = res["metrics"]
                sec = res["timings"]["localize"] + res["refinement"].get("seconds", {}).get("pose", 0.0)
                rows.append(
                    dict(
                        part="localize",
                        knob=knob,
                        value=ov.split("=", 1)[1],
                        seconds=sec,
                        psnr=m["psnr"],
                        ssim=m["ssim"],
                        error_mm=1e3 * m["occluder_error_m"],
                    )
                )
                print(rows[-1], flush=True)
    print(f"\nSpeed vs error ({machine()})")
    print_table(
        rows,
        ["part", "knob", "value", "seconds", "psnr", "ssim", "error_mm"],
        {"seconds": ".2f", "psnr": ".2f", "ssim": ".3f", "error_mm": ".2f"},
    )
    write_json("speed_vs_error.json", dict(rows=rows))
    _plot(rows)


def _plot(rows) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 2, figsize=(11, 4))
    for part, a, key, label in (
        ("reconstruct", ax[0], "psnr", "PSNR [dB]"),
        ("localize", ax[1], "error_mm", "occluder error [mm]"),
    ):
        knobs = list(dict.fromkeys(r["knob"] for r in rows if r["part"] == part))
        for j, k in enumerate(knobs):
            rs = [r for r in rows if r["part"] == part and r["knob"] == k]
            a.plot([r["seconds"] for r in rs], [r[key] for r in rs], "-o", color=f"C{j}", label=k)
            for r in rs:
                a.annotate(
                    r["value"], (r["seconds"], r[key]), fontsize=6, xytext=(3, 3), textcoords="offset points"
                )
        a.set(
            xscale="log",
            xlabel="seconds (reconstruct stage)"
            if part == "reconstruct"
            else "seconds (localize + refine pose)",
            ylabel=label,
            title=part,
        )
        a.grid(True, alpha=0.3)
        a.legend(fontsize=7)
    fig.tight_layout()
    RESULTS.mkdir(parents=True, exist_ok=True)
    fig.savefig(RESULTS / "speed_vs_error.png", dpi=120)


if __name__ == "__main__":
    main()
