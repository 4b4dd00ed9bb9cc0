"""The pose information left under ambient light: Cramér–Rao bounds of the occluder pose.

Table 1's card at (0.52, 0.57, 0.30) in front of the 100^2 shapes scene (the simulation's truth,
taken as known), the noise of configs/ambient.yaml's photo (45 dB, SBR 1: sigma from
``simulate_from_config``, per 126^2 pixel), walls of 63^2 and 126^2 pixels (sigma scaled to the
binning), and :func:`torchperiscope.analysis.pose_crb` with

* ``background`` None / 2 / 4 / 6: no ambient term, or a free polynomial of that degree per
  channel (configs/ambient.yaml projects out degree 6: lamp light needs it);
* ``placement`` known / free: the scene's placement in its plane known to the bit, or a free
  nuisance. Translating the card parallel to the wall casts exactly the shadows of the scene
  shifted by ``D / (D - y)`` = 2.24 times as much, so with the placement known the bound counts
  information that no estimator of an unknown scene has (a fixed scene grid fakes it: the
  pose-score lattice, experiments/ambient_localization.py);
* ``scene`` known / 16^2 / 32^2: the truth known but for a gain per channel, or every patch of a
  16^2 or 32^2 grid free (the estimators of torchperiscope.localization reconstruct the scene on
  such a grid; the truth binned to it is only where the bound is evaluated).

``P(<= 5 mm)`` is the probability that a Gaussian error with the bound's covariance is within
issue 4's 5 mm (translation norm).

Run:  python experiments/ambient_crb.py     (under a minute on 2 cores)
Writes results/ambient_crb.{json,png}.
"""

from __future__ import annotations

import math
import time
from pathlib import Path

import torch
from _common import RESULTS, machine, print_table, write_json
from table1 import TRUTH

from torchperiscope.analysis import pose_crb, rebinned_sigma
from torchperiscope.config import load_config
from torchperiscope.geometry import area_resample
from torchperiscope.pipeline import build_geometry, build_occluder, simulate_from_config
from torchperiscope.simulate import builtin_scene

CONFIG = Path(__file__).resolve().parents[1] / "configs" / "ambient.yaml"
WALLS = (63, 126)
BACKGROUNDS = (None, 2, 4, 6)
SCENES = ("known", 16, 32)  # the truth known up to gains, or a free grid of n^2 patches
RADIUS = 0.005


def main() -> None:
    cfg = load_config(CONFIG)
    sim, _, _ = simulate_from_config(cfg)
    photo_res = cfg.photo.resolution[0]
    truth = builtin_scene(cfg.simulate.scene.removeprefix("builtin:"), tuple(cfg.simulate.resolution))[None]
    g0 = build_geometry(cfg).with_resolution(scene=tuple(cfg.simulate.resolution))
    occ = build_occluder(cfg)
    pose = torch.from_numpy(TRUTH[None].copy())
    rows = []
    for wall in WALLS:
        sigma = rebinned_sigma(sim.sigma, (photo_res, photo_res), (wall, wall))
        for model in SCENES:
            n = truth.shape[-1] if model == "known" else model
            g = g0.with_resolution(scene=(n, n), wall=(wall, wall))
            f = truth if model == "known" else area_resample(truth, (n, n))
            for bg in BACKGROUNDS:
                for shift in (False, True):
                    t = time.perf_counter()
                    res = pose_crb(
                        g,
                        occ,
                        pose,
                        f,
                        sigma,
                        background=bg,
                        shift=shift,
                        free_scene=model != "known",
                        gain=model == "known",
                        quadrature=1 if model == "known" else 2,
                        width=0.5,
                    )
                    sd = 1e3 * res.std[0]
                    rows.append(
                        dict(
                            wall=f"{wall}^2",
                            scene="known" if model == "known" else f"free {n}^2",
                            background="none" if bg is None else f"degree {bg}",
                            placement="free" if shift else "known",
                            sd_x_mm=float(sd[0]),
                            sd_y_mm=float(sd[1]),
                            sd_z_mm=float(sd[2]),
                            p_within=float(res.within(RADIUS)[0]),
                            seconds=time.perf_counter() - t,
                        )
                    )
                    r = rows[-1]
                    sds = " / ".join(f"{r[f'sd_{a}_mm']:.2f}" for a in "xyz")
                    print(
                        f"wall {r['wall']}, scene {r['scene']}, background {r['background']}, "
                        f"placement {r['placement']}: sd {sds} mm, P(<= 5 mm) {r['p_within']:.2f}, "
                        f"{r['seconds']:.0f} s",
                        flush=True,
                    )
    frames = _frame_rows(sim, g0, occ, pose, truth, photo_res)
    print(f"\nPose CRB, Table 1 card, SBR 1 noise (sigma {sim.sigma:.3g} per 126^2 pixel); {machine()}")
    cols = ["wall", "scene", "background", "placement", "sd_x_mm", "sd_y_mm", "sd_z_mm", "p_within"]
    print_table(rows, cols, {c: ".2f" for c in cols[4:]})
    print("\nWith an ambient frame subtracted (the noise of both frames), scene free, placement free")
    print_table(frames, ["wall", "scene", "frame", *cols[4:]], {c: ".2f" for c in cols[4:]})
    write_json(
        "ambient_crb.json",
        dict(
            rows=rows,
            frames=frames,
            truth=TRUTH.tolist(),
            sigma_126=sim.sigma,
            radius_m=RADIUS,
            config=str(CONFIG.name),
        ),
    )
    _plot(rows)


def _frame_rows(sim, g0, occ, pose, truth, photo_res) -> list[dict]:
    """The bound after subtracting an ambient frame: twice the noise variance, a free constant per
    channel, and the frame's lamp light either exact or with a free amplitude per channel (the
    lamps drifted between the exposures)."""
    out = []
    for wall in WALLS:
        sigma = math.sqrt(2) * rebinned_sigma(sim.sigma, (photo_res, photo_res), (wall, wall))
        lamps = area_resample(sim.ambient, (wall, wall))[0][:, None]  # (C, 1, H, W)
        for n in (16, 32):
            g = g0.with_resolution(scene=(n, n), wall=(wall, wall))
            f = area_resample(truth, (n, n))
            for label, extra in (("exact", None), ("free amplitude", lamps)):
                res = pose_crb(
                    g,
                    occ,
                    pose,
                    f,
                    sigma,
                    background=0,
                    free_scene=True,
                    gain=False,
                    nuisance=extra,
                    width=0.5,
                )
                sd = 1e3 * res.std[0]
                out.append(
                    dict(
                        wall=f"{wall}^2",
                        scene=f"free {n}^2",
                        frame=label,
                        sd_x_mm=float(sd[0]),
                        sd_y_mm=float(sd[1]),
                        sd_z_mm=float(sd[2]),
                        p_within=float(res.within(RADIUS)[0]),
                    )
                )
    return out


def _plot(rows) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(WALLS), figsize=(10, 3.6), sharey=True)
    labels = ["none" if b is None else f"degree {b}" for b in BACKGROUNDS]
    for ax, wall in zip(axes, WALLS, strict=True):
        for k, scene in enumerate(sorted({r["scene"] for r in rows}, key=[r["scene"] for r in rows].index)):
            for placement, style in (("known", "s--"), ("free", "o-")):
                mine = {
                    r["background"]: math.hypot(r["sd_x_mm"], r["sd_z_mm"])
                    for r in rows
                    if r["wall"] == f"{wall}^2" and r["scene"] == scene and r["placement"] == placement
                }
                ax.semilogy(
                    labels,
                    [mine[b] for b in labels],
                    style,
                    color=f"C{k}",
                    ms=4,
                    label=f"scene {scene}, placement {placement}",
                )
        ax.axhline(RADIUS * 1e3, color="k", lw=0.6, ls=":")
        ax.set_title(f"wall {wall}^2", fontsize=9)
        ax.set_xlabel("free background (ambient model)")
    axes[0].set_ylabel("in-plane CRB, hypot(sd x, sd z) [mm]")
    axes[-1].legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    fig.suptitle(
        "Occluder pose bound at SBR 1 noise: with the scene's placement free, a free background takes "
        "what tells a translation from a scene shift",
        fontsize=9,
    )
    fig.tight_layout()
    RESULTS.mkdir(parents=True, exist_ok=True)
    fig.savefig(RESULTS / "ambient_crb.png", dpi=130)
    plt.close(fig)


if __name__ == "__main__":
    main()
