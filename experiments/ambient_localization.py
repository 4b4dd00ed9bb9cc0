"""Occluder localization under ambient light at SBR 1, over lamp layouts (issue 4's open target).

Table 1's card and photo (1008^2, 8 x 8 sources per pixel of the 100^2 truth, 45 dB, binned to
126^2) with ambient light from three random point lamps (``simulate.ambient_field``; the layout
and the noise follow ``simulate.seed``) at SBR 1, and the 10 cm search box whose centre is 2 cm
from the truth (as experiments/table1.py). Per layout and scoring setup: the localization error,
the error after refinement from that estimate, and the error after refinement from the *true*
pose (the refinement model's own bias). Setups:

* ``evidence, bg 2``: the evidence score with a free quadratic background, the 16^2 x 32^2
  search (configs/ambient.yaml before the profile score);
* ``profile, bg 6, 32^2 refine``: the profile score (no Occam factor), a free degree-6
  background, the 16^2 x 63^2 search, one refinement start on 24^2 x 42^2 then 32^2 x 63^2;
* ``profile, bg 6``: configs/ambient.yaml as shipped: the same search, then 13 refinement starts
  (``refine.spread`` 3 and 9 mm) on the search's 16^2 x 63^2 model, the best-scoring end kept;
* ``ambient frame``: configs/ambient_frame.yaml: the same photo minus an ambient frame (the same
  lamps with the scene dark, its own noise), then the dark-room settings of Table 1.

A free background costs the information that tells a translation of the card parallel to the wall
from a shift of the scene: the pose CRB with the scene free and a degree-6 background is several
centimetres along x and z (experiments/ambient_crb.py), so the first three setups are decided by
their scene grids' lattices, not by the data; the ambient frame gives that information back.

It also scans the shipped score along x and z through the true pose on the first layout, with
16^2 and 32^2 scene models (results/ambient_ripple.png): translating a card parallel to the wall
is the same as shifting the scene by ``D / (D - y)`` times as much, so a piecewise-constant scene
model scores a lattice of poses (period: one scene patch, mapped back) where its patch edges meet
the scene's own edges.

``--deficits`` measures, instead, what each photo (the same layouts and ``--redraws`` noise
draws) holds against the truth's lattice neighbours: ``localization.shift_neighbours`` at the true
pose with the shipped score (last refinement width), the lattice of the 16^2 scene grid (11.4 mm in
x, 8.6 mm in z), scored on 16^2 and 32^2 scene models (63^2 wall; ``--models``); a negative
deficit is a neighbour that scores higher than the truth (results/ambient_deficits[_<scene>].{json,png}).
``--ground G1,G2,...`` repeats it with the truth plus a uniform ground of each level (the scene
lit up to its rectangle's edges by that much; ``ambient_deficits_<scene>_ground.json``, .png).

``--redraws N`` repeats the shipped setup and the ambient-frame setup (localize + refine) on N more
noise draws per layout (the same clean photo and lamps, Gaussian noise of the same sigma from
generator seeds 11, 12, ...; for the frame setup, photo and frame, seeds 100 (layout + 1) + 11, ...),
so the fraction within 5 mm is not one draw's luck.

``--scene rings`` simulates the photos from another builtin truth (a scene lit up to its
rectangle's edges, as a monitor filling the scene rectangle: there the edges tell the card's
translation from a shift of the scene, and a free background no longer takes that information);
``--setups`` runs only the named setups (separated by ``;``: the names hold commas); ``--tag T``
appends ``_T`` to the result files' names (so a partial run leaves the full one's files as they are).

Run:  python experiments/ambient_localization.py [--seeds 0,1,2,3] [--redraws 4] [--scene shapes]
      [--deficits [--ground 0.02,0.05] [--models 16,32]]
Writes results/ambient_localization.{json,png} and results/ambient_ripple.png (another scene:
``ambient_localization_<scene>.*``, ``ambient_ripple_<scene>.png``; then ``_<tag>``).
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
from torchperiscope.localization import localization_score, localize, refine, shift_neighbours
from torchperiscope.pipeline import (
    build_geometry,
    build_occluder,
    localize_options,
    refine_options,
    search_box,
    simulate_from_config,
)

CONFIG = Path(__file__).resolve().parents[1] / "configs" / "ambient.yaml"
FRAME = CONFIG.with_name("ambient_frame.yaml")
BOX = _box(TRUTH + OFFSET, 0.05)  # Table 1's offset box: centre 2 cm from the truth
OLD_REFINE = [
    "refine.scene_resolutions=[[24, 24], [32, 32]]",
    "refine.wall_resolutions=[[42, 42], [63, 63]]",
    "refine.spread=[]",
]
SETUPS = {  # name: (config, overrides)
    "evidence, bg 2": (
        CONFIG,
        [
            "localize.method=evidence",
            "localize.background=2",
            "localize.wall_resolution=[32, 32]",
            "refine.method=null",
            "refine.background=null",
            *OLD_REFINE,
        ],
    ),
    "profile, bg 6, 32^2 refine": (CONFIG, OLD_REFINE),
    "profile, bg 6": (CONFIG, []),
    "ambient frame": (FRAME, []),
}
REDRAWN = ("profile, bg 6", "ambient frame")
RIPPLE_MM = np.arange(-12.0, 12.01, 1.0)  # offsets from the truth along one axis


def _err(p) -> float:
    return 1e3 * float(np.linalg.norm(np.asarray(p, dtype=float).ravel()[:3] - TRUTH))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="0,1,2,3", help="lamp layouts (simulate.seed), comma-separated")
    ap.add_argument("--redraws", type=int, default=0, help="extra noise draws per layout (REDRAWN setups)")
    ap.add_argument("--drift", action="store_true", help="only the ambient frame under lamp drift")
    ap.add_argument("--scene", default="shapes", help="the builtin truth (simulate.scene)")
    ap.add_argument("--setups", default=";".join(SETUPS), help="setups to run, separated by ';'")
    ap.add_argument("--tag", default="", help="appended to the result files' names")
    ap.add_argument("--deficits", action="store_true", help="only the truth's lattice-neighbour deficits")
    ap.add_argument("--ground", default="", help="with --deficits: uniform ground levels added to the truth")
    ap.add_argument("--models", default="16,32", help="with --deficits: scene models n (n^2, 63^2 wall)")
    args = ap.parse_args()
    seeds = [int(s) for s in args.seeds.split(",")]
    if args.drift:
        return _drift(seeds)
    if args.deficits:
        models = [int(n) for n in args.models.split(",")]
        grounds = [float(v) for v in args.ground.split(",")] if args.ground else [0.0]
        return _deficits(seeds, args.redraws, args.scene, args.tag, models, grounds)
    unknown = [k for k in args.setups.split(";") if k not in SETUPS]
    if unknown:
        ap.error(f"--setups: unknown {unknown}; expected names from {list(SETUPS)}")
    setups = {k: SETUPS[k] for k in args.setups.split(";")}
    scene = [f"simulate.scene=builtin:{args.scene}"]
    suffix = "" if args.scene == "shapes" else f"_{args.scene}"
    if args.tag:
        suffix += f"_{args.tag}"
    rows, redraws = [], []
    for seed in seeds:
        # the frame config simulates the same photo as configs/ambient.yaml, and the frame after it
        cfg = load_config(FRAME, [f"occluder.search={BOX}", f"simulate.seed={seed}", *scene])
        occ = build_occluder(cfg)
        sim, _, _ = simulate_from_config(cfg)
        for name, (path, overrides) in setups.items():
            c = load_config(path, [f"occluder.search={BOX}", f"simulate.seed={seed}", *scene, *overrides])
            y = sim.photo - sim.ambient_frame if c.simulate.ambient_frame else sim.photo
            g = build_geometry(c)
            t0 = time.perf_counter()
            loc = localize(y, g, occ, search_box(c), **localize_options(c))
            t1 = time.perf_counter()
            ref = refine(y, g, occ, loc.position, **refine_options(c))
            t2 = time.perf_counter()
            own = refine(y, g, occ, torch.from_numpy(TRUTH[None].copy()), **refine_options(c))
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
                    ends_mm=[_err(e) for e in ref.ends[0]],
                    end_scores=ref.end_scores[0].tolist(),
                    ambiguity_mm=1e3 * float(ref.ambiguity[0]),
                )
            )
            r = rows[-1]
            print(
                f"layout {seed}, {name}: localized {r['loc_mm']:.1f} mm, refined {r['refined_mm']:.1f} mm, "
                f"refined from the truth {r['from_truth_mm']:.1f} mm "
                f"({r['t_localize']:.0f} + {r['t_refine']:.0f} s)",
                flush=True,
            )
        for name in [n for n in REDRAWN if n in setups]:
            path, overrides = SETUPS[name]
            c = load_config(path, [f"occluder.search={BOX}", f"simulate.seed={seed}", *scene, *overrides])
            redraws += _redraws(c, sim, args.redraws, name)
    cols = ["seed", "setup", "loc_mm", "refined_mm", "from_truth_mm", "t_localize", "t_refine"]
    print(f"\nSBR 1, box centre 2 cm off, the {args.scene} scene ({machine()})")
    print_table(rows, cols, {c: ".1f" for c in cols[2:]})
    for name in setups:
        mine = [r for r in rows if r["setup"] == name]
        print(
            f"{name}: median refined {np.median([r['refined_mm'] for r in mine]):.1f} mm, "
            f"median from the truth {np.median([r['from_truth_mm'] for r in mine]):.1f} mm"
        )
    if redraws:
        print(f"\n{' and '.join(REDRAWN)} on {args.redraws} more noise draws per layout")
        fmt = {"loc_mm": ".1f", "refined_mm": ".1f", "ambiguity_mm": ".1f"}
        print_table(redraws, ["setup", "seed", "noise", "loc_mm", "refined_mm", "ambiguity_mm"], fmt)
    for name in [n for n in REDRAWN if n in setups]:
        mine = [r for r in rows if r["setup"] == name] + [r for r in redraws if r["setup"] == name]
        ok = sum(r["refined_mm"] <= 5.0 for r in mine)
        med = np.median([r["refined_mm"] for r in mine])
        print(f"{name}: {ok} of {len(mine)} photos within 5 mm, median {med:.1f} mm")
    both = [r for r in rows if r["setup"] == "profile, bg 6"] + [
        r for r in redraws if r["setup"] == "profile, bg 6"
    ]
    flagged = [r for r in both if r["ambiguity_mm"] > 2.0]
    misses = [r for r in both if r["refined_mm"] > 5.0]
    print(
        f"shipped setup: {len(misses)} of {len(both)} photos > 5 mm off, {len(flagged)} flagged ambiguous "
        f"(> 2 mm between ends within 3 log units), {sum(r['refined_mm'] > 5.0 for r in flagged)} of "
        "them misses"
    )
    ripple = _ripple(seeds[0], scene)
    write_json(
        f"ambient_localization{suffix}.json",
        dict(
            rows=rows,
            redraws=redraws,
            truth=TRUTH.tolist(),
            box=BOX,
            scene=args.scene,
            setups={k: [p.name, o] for k, (p, o) in setups.items()},
            ripple=ripple,
        ),
    )
    _plot(rows, seeds, redraws, setups, args.scene, f"ambient_localization{suffix}.png")
    _plot_ripple(ripple, f"ambient_ripple{suffix}.png")


NEIGHBOURS = ["x-, z-", "x-", "x-, z+", "z-", "z+", "x+, z-", "x+", "x+, z+"]  # shift_neighbours' order


def _deficits(seeds, n_redraws: int, scene: str, tag: str, models, grounds) -> None:
    """Per photo (layout, noise draw, ground level), the truth's lattice neighbours' deficits on
    each scene model (n^2, on the 63^2 wall)."""
    from torchperiscope.simulate import BUILTIN_SCENES

    rows = []
    for ground, seed in [(v, s) for v in grounds for s in seeds]:
        truth_name = scene if ground == 0 else f"{scene}+{ground:g}"
        if truth_name not in BUILTIN_SCENES:  # the truth lit up to its edges by ``ground``
            BUILTIN_SCENES[truth_name] = lambda h, w, f=BUILTIN_SCENES[scene], v=ground: f(h, w) + v
        cfg = load_config(
            CONFIG,
            [f"occluder.search={BOX}", f"simulate.seed={seed}", f"simulate.scene=builtin:{truth_name}"],
        )
        sim, _, _ = simulate_from_config(cfg)
        g, occ, opts = build_geometry(cfg), build_occluder(cfg), refine_options(cfg)
        score = {k: opts[k] for k in ("method", "background", "quadrature", "emitter")}
        photos = [("table", sim.photo)]  # and the noise draws of _redraws
        photos += [(11 + k, _redrawn(sim, torch.Generator().manual_seed(11 + k))) for k in range(n_redraws)]
        truth = torch.from_numpy(TRUTH[None].copy())
        for noise, y in photos:
            for n in models:
                gm = g.with_resolution(scene=(n, n), wall=(63, 63))
                t0 = time.perf_counter()
                _, deficit = shift_neighbours(
                    y, gm, occ, truth, lattice=(16, 16), width=opts["widths"][-1], **score
                )
                d = deficit[0].tolist()
                rows.append(
                    dict(
                        ground=ground,
                        seed=seed,
                        noise=noise,
                        model=n,
                        deficits=d,
                        seconds=time.perf_counter() - t0,
                    )
                )
                j = int(np.argmin(d))
                print(
                    f"{truth_name}, layout {seed}, noise {noise}, {n}^2: nearest {NEIGHBOURS[j]} {d[j]:+.1f} "
                    f"({' '.join(f'{v:.0f}' for v in d)})",
                    flush=True,
                )
    edges = {v: _edge_ratio(scene, v) for v in grounds}
    summary = []
    for ground, n in [(v, n) for v in grounds for n in models]:
        D = np.array([r["deficits"] for r in rows if r["model"] == n and r["ground"] == ground])
        summary.append(
            dict(
                ground=ground,
                edges_to_mean=edges[ground],
                model=n,
                photos=len(D),
                truth_outscored=int((D.min(1) < 0).sum()),
                nearest_median=float(np.median(D.min(1))),
                median=np.median(D, 0).tolist(),
                sd=D.std(0, ddof=1).tolist() if len(D) > 1 else None,
            )
        )
        r = summary[-1]
        print(
            f"ground +{ground:g} (edges {edges[ground]:.2f} of the mean), {n}^2 model: a neighbour "
            f"outscores the truth on {r['truth_outscored']} of {len(D)} photos; nearest neighbour's "
            f"median {r['nearest_median']:.1f}; median per neighbour "
            + ", ".join(f"{k} {v:.0f}" for k, v in zip(NEIGHBOURS, r["median"], strict=True))
        )
    name = "ambient_deficits" + ("" if scene == "shapes" else f"_{scene}")
    name += "_ground" if grounds != [0.0] else ""
    name += f"_{tag}" if tag else ""
    out = dict(rows=rows, summary=summary, scene=scene, truth=TRUTH.tolist(), machine=machine())
    write_json(f"{name}.json", out)
    if grounds == [0.0]:
        _plot_deficits(rows, models, scene, f"{name}.png")
    else:
        _plot_ground(summary, models, scene, f"{name}.png")


def _edge_ratio(scene: str, ground: float) -> float:
    """The 100^2 truth's (plus ``ground``) mean over its outermost rows and columns, relative to
    its mean (README: "edges / mean")."""
    from torchperiscope.simulate import builtin_scene

    f = builtin_scene(scene) + ground
    edges = torch.stack([f[:, 0].mean(), f[:, -1].mean(), f[:, :, 0].mean(), f[:, :, -1].mean()]).mean()
    return float(edges / f.mean())


def _plot_deficits(rows, models, scene: str, filename: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(models), figsize=(5 * len(models), 3.4), sharey=True, squeeze=False)
    for ax, n in zip(axes[0], models, strict=True):
        D = np.array([r["deficits"] for r in rows if r["model"] == n])
        for j in range(D.shape[1]):
            ax.scatter(np.full(len(D), j) + np.linspace(-0.2, 0.2, len(D)), D[:, j], s=10, color=f"C{j % 10}")
        ax.axhline(0, color="k", lw=0.6)
        ax.set_yscale("symlog", linthresh=10)
        ax.set_xticks(range(len(NEIGHBOURS)), NEIGHBOURS, fontsize=7, rotation=30)
        ax.set_title(f"{n}^2 scene model, 63^2 wall", fontsize=9)
    axes[0, 0].set_ylabel("score(truth) - score(neighbour) [log units]")
    fig.suptitle(
        f"What each photo holds against the truth's 16^2-lattice neighbours ({scene} scene, SBR 1, bg 6; "
        "below 0: the neighbour wins)",
        fontsize=9,
    )
    fig.tight_layout()
    RESULTS.mkdir(parents=True, exist_ok=True)
    fig.savefig(RESULTS / filename, dpi=120)
    plt.close(fig)


def _plot_ground(summary, models, scene: str, filename: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a, b) = plt.subplots(1, 2, figsize=(10, 3.4))
    for k, n in enumerate(models):
        mine = [r for r in summary if r["model"] == n]
        x = [r["edges_to_mean"] for r in mine]
        a.plot(x, [r["nearest_median"] for r in mine], "o-", color=f"C{k}", label=f"{n}^2 scene model")
        b.plot(x, [r["truth_outscored"] / r["photos"] for r in mine], "o-", color=f"C{k}", label=f"{n}^2")
    a.axhline(0, color="k", lw=0.6)
    a.set_yscale("symlog", linthresh=10)
    a.set_ylabel("nearest neighbour's deficit,\nmedian [log units]")
    b.set_ylabel("fraction of photos where\na neighbour outscores the truth")
    for ax in (a, b):
        ax.set_xlabel("scene brightness at its rectangle's edges / its mean")
        ax.legend(fontsize=8)
    fig.suptitle(f"The {scene} scene plus a uniform ground: SBR 1, bg 6, the 16^2 lattice", fontsize=9)
    fig.tight_layout()
    RESULTS.mkdir(parents=True, exist_ok=True)
    fig.savefig(RESULTS / filename, dpi=120)
    plt.close(fig)


def _drift(seeds) -> None:
    """The ambient-frame setup with the frame's lamps dimmer by ``e`` (its noise unchanged): the
    frame subtracted only (the shipped ``photo.ambient_drift: false``; also with a free quadratic),
    or each channel's drift profiled out of the refinement's score (``true``: ``frame=`` of
    ``refine``, errors-in-variables regression on the noisy frame; the search, as the pipeline's,
    on the plain difference: with the drift free its coarse models went 48 mm astray)."""
    variants = {
        "subtracted, constant": ([], 0),
        "subtracted, quadratic": ([], 2),
        "drift estimated, constant": (["photo.ambient_drift=true"], 0),
    }
    rows = []
    for seed in seeds:
        base = [f"occluder.search={BOX}", f"simulate.seed={seed}"]
        sim, _, _ = simulate_from_config(load_config(FRAME, base))
        noise = sim.ambient_frame - sim.ambient
        for e in (0.0, 0.01, 0.03, 0.1):
            frame = (1 - e) * sim.ambient + noise
            for name, (over, bg) in variants.items():
                c = load_config(FRAME, [*base, *over, f"localize.background={bg}"])
                g, occ = build_geometry(c), build_occluder(c)
                y, fk = sim.photo - frame, dict(frame=frame) if c.photo.ambient_drift else {}
                loc = localize(y, g, occ, search_box(c), **localize_options(c))  # as the pipeline: plain
                ref = refine(y, g, occ, loc.position, **fk, **refine_options(c))
                eps = ref.drift
                rows.append(
                    dict(
                        seed=seed,
                        drift=e,
                        variant=name,
                        loc_mm=_err(loc.position),
                        refined_mm=_err(ref.position),
                        eps=None if eps is None else eps[0].tolist(),
                    )
                )
                r = rows[-1]
                what = f"layout {seed}, drift {e:.0%}, {name}"
                est = (
                    ""
                    if eps is None
                    else f" (drift estimated {', '.join(f'{100 * v:+.2f}' for v in r['eps'])} %)"
                )
                print(f"{what}: {r['loc_mm']:.1f} -> {r['refined_mm']:.1f} mm{est}")
    print(f"\nAmbient frame under lamp drift ({machine()})")
    print_table(
        rows, ["seed", "drift", "variant", "loc_mm", "refined_mm"], {"loc_mm": ".1f", "refined_mm": ".1f"}
    )
    write_json("ambient_drift.json", dict(rows=rows, truth=TRUTH.tolist(), box=BOX))


def _redraws(cfg, sim, n: int, name: str) -> list[dict]:
    """Setup ``name`` (config ``cfg``) on ``n`` fresh noise draws of ``sim``'s clean photo and lamps
    (and of its ambient frame, when ``cfg`` takes one: photo minus frame does not depend on the
    lamps, so there each layout draws its own noise, seeds 100 (layout + 1) + 11, ...)."""
    g, occ = build_geometry(cfg), build_occluder(cfg)
    base = 100 * (cfg.simulate.seed + 1) + 11 if cfg.simulate.ambient_frame else 11
    out = []
    for k in range(n):
        gen = torch.Generator().manual_seed(base + k)
        y = _redrawn(sim, gen)
        if cfg.simulate.ambient_frame:
            y = (
                y
                - sim.ambient
                - sim.sigma * torch.randn(sim.clean.shape, generator=gen, dtype=sim.clean.dtype)
            )
        loc = localize(y, g, occ, search_box(cfg), **localize_options(cfg))
        ref = refine(y, g, occ, loc.position, **refine_options(cfg))
        out.append(
            dict(
                setup=name,
                seed=cfg.simulate.seed,
                noise=base + k,
                loc_mm=_err(loc.position),
                refined_mm=_err(ref.position),
                offset_mm=(1e3 * (ref.position[0, :3].numpy() - TRUTH)).tolist(),
                ambiguity_mm=1e3 * float(ref.ambiguity[0]),
            )
        )
        r = out[-1]
        print(
            f"{name}, layout {r['seed']}, noise {r['noise']}: {r['loc_mm']:.1f} -> {r['refined_mm']:.1f} mm"
        )
    return out


def _redrawn(sim, gen: torch.Generator) -> torch.Tensor:
    """``sim``'s photo with new Gaussian noise of its sigma, drawn from ``gen``."""
    return (
        sim.clean
        + sim.ambient
        + sim.sigma * torch.randn(sim.clean.shape, generator=gen, dtype=sim.clean.dtype)
    )


def _ripple(seed: int, scene: list[str]) -> dict:
    """The shipped refinement score (its last width) along x and along z through the true pose,
    relative to each curve's maximum, for 16^2 and 32^2 scene models on the 63^2 wall."""
    cfg = load_config(CONFIG, [f"simulate.seed={seed}", *scene])
    sim, _, _ = simulate_from_config(cfg)
    g, occ, opts = build_geometry(cfg), build_occluder(cfg), refine_options(cfg)
    score = {k: opts[k] for k in ("method", "background", "quadrature", "emitter")}
    out = dict(seed=seed, offsets_mm=RIPPLE_MM.tolist(), width=opts["widths"][-1], curves={})
    out["scene"] = cfg.simulate.scene.removeprefix("builtin:")
    for axis, name in ((0, "x"), (2, "z")):
        P = np.tile(TRUTH, (len(RIPPLE_MM), 1))
        P[:, axis] += RIPPLE_MM * 1e-3
        for n in (16, 32):
            gm = g.with_resolution(scene=(n, n), wall=(63, 63))
            s = localization_score(sim.photo, gm, occ, torch.from_numpy(P), width=out["width"], **score)
            s = s.score[0]
            out["curves"][f"{name}, {n}^2 scene"] = (s - s.max()).tolist()
    return out


def _plot_ripple(ripple: dict, filename: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(9, 3.4), sharey=False)
    for ax, name in zip(axes, "xz", strict=True):
        for k, (label, v) in enumerate((k, v) for k, v in ripple["curves"].items() if k.startswith(name)):
            ax.plot(ripple["offsets_mm"], v, "o-", ms=3, color=f"C{k}", label=label.split(", ")[1])
        ax.axvline(0, color="k", lw=0.6, ls=":")
        ax.set_xlabel(f"{name} - true {name} [mm]")
        ax.set_ylabel("profile score - max [log units]")
        ax.legend(fontsize=8)
    scene = ripple.get("scene", "shapes")
    fig.suptitle(
        f"Pose score through the truth ({scene} scene, layout {ripple['seed']}, SBR 1, bg 6, "
        f"width {ripple['width']:g}): a lattice where the scene is dark at its rectangle's edges",
        fontsize=9,
    )
    fig.tight_layout()
    fig.savefig(RESULTS / filename, dpi=130)
    plt.close(fig)


def _plot(rows, seeds, redraws, setups, scene: str, filename: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    keys = [
        ("loc_mm", "localized", 0.35),
        ("refined_mm", "refined", 1.0),
        ("from_truth_mm", "refined from the truth", 0.6),
    ]
    fig, ax = plt.subplots(figsize=(10, 3.6))
    n = len(setups) * len(keys)
    w = 0.8 / n
    for j, name in enumerate(setups):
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
    redrawn = [n for n in REDRAWN if n in setups]
    for name in redrawn:  # the refined error on the other noise draws, beside the setup's bar
        j, k = list(setups).index(name), 1
        mine = [r for r in redraws if r["setup"] == name]
        xs = [seeds.index(r["seed"]) + (j * len(keys) + k) * w for r in mine]
        label = "other noise draws" if name == redrawn[0] else None
        ax.scatter(xs, [r["refined_mm"] for r in mine], s=12, color="k", zorder=3, label=label)
    ax.axhline(5, color="k", lw=0.6, ls=":")
    ax.set_yscale("log")
    ax.set_xticks(np.arange(len(seeds)) + 0.4 - w / 2, [f"layout {s}" for s in seeds])
    ax.set_ylabel("occluder error [mm] (log)")
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    ax.set_title(
        f"SBR 1 (three random lamps), the {scene} scene, search box centre 2 cm off; target 5 mm", fontsize=9
    )
    fig.tight_layout()
    RESULTS.mkdir(parents=True, exist_ok=True)
    fig.savefig(RESULTS / filename, dpi=120)


if __name__ == "__main__":
    main()
