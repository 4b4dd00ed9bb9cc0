"""Impulse pixels: what a render's fireflies and a sensor's hot and dead sites do to the pipeline,
with and without their repair at load time (``photo.impulses``, camera.repair_impulses).

The paper's synthetic photo (``configs/paper_synthetic.yaml``: Table 1's card, a 100^2 truth, 8 x 8
sources per truth pixel) rendered on the 1008^2 wall *without* binning, its noise drawn per 1008^2
pixel (26.9 dB there, 45 dB once binned 8 x 8, as the shipped photo), saved as .npy and
reconstructed through ``torchperiscope reconstruct`` (pipeline.reconstruct; binned to 126^2 at
load) with the shipped config (``impulses: 8``) and with ``photo.impulses=null``. Impulses added:

* ``fireflies``: a fraction of the pixels gets ``a`` times the photo's mean level in a random
  colour, ``a`` log-uniform in [10, 1000] (a path tracer's rare high-energy samples);
* ``splatted fireflies``: the same, spread as a renderer splats them over a Gaussian
  reconstruction filter (0.5 px standard deviation, 5 x 5: 62 % in the centre pixel);
* ``hot / dead sites``: a fraction of the pixel values, one channel each, half raised by ``a``
  times the mean level (``a`` log-uniform in [1, 30]), half read as 0.

Run:  python experiments/impulses.py [--quick]   (--quick: none and fireflies 1e-4 only)
Writes results/impulses.json and results/impulses.png.
"""

from __future__ import annotations

import argparse
import math
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np
import torch
from _common import finish_error_psnr, machine, print_table, write_json

from torchperiscope.config import load_config
from torchperiscope.geometry import area_resample
from torchperiscope.metrics import compare
from torchperiscope.pipeline import reconstruct, simulate_from_config

CONFIG = Path(__file__).resolve().parents[1] / "configs" / "paper_synthetic.yaml"
TRUTH = np.array([0.52, 0.57, 0.30])
FINE = 1008  # the rendered wall grid, binned 8 x 8 to the config's 126^2 at load
CASES = {"none": ("none", 0.0), "fireflies 1e-5": ("firefly", 1e-5), "fireflies 1e-4": ("firefly", 1e-4)}
CASES |= {"fireflies 1e-3": ("firefly", 1e-3), "splatted fireflies 1e-4": ("splat", 1e-4)}
CASES |= {"hot / dead sites 1e-4": ("site", 1e-4)}


def add_impulses(photo: torch.Tensor, kind: str, fraction: float, gen: torch.Generator) -> torch.Tensor:
    """``photo`` (3, H, W) with impulses of ``kind`` at ``fraction`` of its pixels (see above)."""
    out = photo.clone()
    C, H, W = photo.shape
    level = float(photo.mean())
    n = round(fraction * H * W)
    if kind == "none" or n == 0:
        return out
    idx = torch.randperm(H * W, generator=gen)[:n]
    i, j = idx // W, idx % W
    if kind in ("firefly", "splat"):
        a = 10 ** (1 + 2 * torch.rand(n, generator=gen, dtype=photo.dtype))
        colour = torch.rand(C, n, generator=gen, dtype=photo.dtype)
        spikes = torch.zeros_like(photo)
        spikes[:, i, j] = a * level * colour / colour.mean(0)
        if kind == "splat":  # spread over a Gaussian reconstruction filter, 0.5 px, 5 x 5
            r = torch.arange(-2, 3, dtype=photo.dtype)
            k = torch.exp(-(r[:, None] ** 2 + r[None] ** 2) / 0.5)
            spikes = torch.nn.functional.conv2d(spikes[:, None], (k / k.sum())[None, None], padding=2)[:, 0]
        out += spikes
    else:
        c = torch.randint(C, (n,), generator=gen)
        a = 10 ** (math.log10(30) * torch.rand(n, generator=gen, dtype=photo.dtype))
        hot = torch.arange(n) % 2 == 0
        out[c, i, j] = torch.where(hot, out[c, i, j] + a * level, torch.zeros_like(a))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="none and fireflies 1e-4 only")
    args = ap.parse_args()
    cases = {k: v for k, v in CASES.items() if not args.quick or k in ("none", "fireflies 1e-4")}
    snr = 45.0 - 20 * math.log10(FINE / 126)
    sim_cfg = load_config(CONFIG, [f"photo.resolution=[{FINE}, {FINE}]", f"simulate.snr_db={snr}"])
    t0 = time.perf_counter()
    sim, gt, _ = simulate_from_config(sim_cfg)
    print(f"rendered {FINE}^2 at {snr:.2f} dB in {time.perf_counter() - t0:.0f} s", flush=True)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        for name, (kind, fraction) in cases.items():
            photo = add_impulses(sim.photo[0], kind, fraction, torch.Generator().manual_seed(1))
            np.save(tmp / "photo.npy", photo.permute(1, 2, 0).numpy())
            for repair in ("8 (shipped)", "off"):
                over = [] if repair != "off" else ["photo.impulses=null"]
                cfg = load_config(CONFIG, [*over, "analysis.cfov=false", "simulate=null"])
                t0 = time.perf_counter()
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")
                    res = reconstruct(tmp / "photo.npy", cfg, tmp / f"run-{len(rows)}")
                wall = time.perf_counter() - t0
                scene = torch.from_numpy(np.load(res["scene_path"])).double()[None]
                truth = area_resample(gt[None].double(), tuple(cfg.scene.resolution))
                repaired = res["photo"].get("impulses", {}).get("count")
                rows.append(
                    dict(
                        case=name,
                        repair=repair,
                        repaired=sum(repaired) if repaired is not None else 0,
                        loc_mm=1e3
                        * float(np.linalg.norm(np.asarray(res["localization"]["position"]) - TRUTH)),
                        refined_mm=1e3 * float(np.linalg.norm(np.asarray(res["occluder_position"]) - TRUTH)),
                        psnr=compare(scene, truth)["psnr"],
                        seconds=wall,
                    )
                )
                r = rows[-1]
                print(
                    f"{name}, repair {repair}: {r['repaired']} repaired, {r['loc_mm']:.1f} -> "
                    f"{r['refined_mm']:.1f} mm, {r['psnr']:.2f} dB ({wall:.0f} s)",
                    flush=True,
                )
    print(f"\nImpulse pixels, configs/paper_synthetic.yaml on a {FINE}^2 render ({machine()})")
    cols = ["case", "repair", "repaired", "loc_mm", "refined_mm", "psnr", "seconds"]
    print_table(rows, cols, {c: ".2f" for c in cols[3:]})
    write_json("impulses.json", dict(rows=rows, truth=TRUTH.tolist(), fine=FINE, snr_db_fine=snr))
    _plot(rows)


def _plot(rows) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cases = list(dict.fromkeys(r["case"] for r in rows))
    fig, ax = plt.subplots(1, 2, figsize=(10, 3.6))
    for j, repair in enumerate(("8 (shipped)", "off")):
        mine = [next(r for r in rows if r["case"] == c and r["repair"] == repair) for c in cases]
        x = np.arange(len(cases)) + 0.4 * j
        ax[0].bar(x, [r["refined_mm"] for r in mine], 0.4, color=f"C{j}", label=f"impulses: {repair}")
        ax[1].bar(x, [r["psnr"] for r in mine], 0.4, color=f"C{j}")
    finish_error_psnr(fig, ax, cases, 0.2, 3, "impulses.png", rotation=20)


if __name__ == "__main__":
    main()
