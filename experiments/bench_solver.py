"""Benchmark: time for TV-FISTA (eq. 11) to reach the PSNR it has after 2000 iterations (+-0.1 dB).

The paper's synthetic setup (configs/paper_synthetic.yaml): a 0.05 m card at (0.52, 0.57, 0.30) in
the D11 geometry, the 100 x 100 ground truth ``builtin:shapes`` rendered with 8 x 8 sources per
pixel onto a 1008^2 wall, area-binned to 126^2, 45 dB
(:func:`torchperiscope.simulate.simulate_photo`); the occluder known; a 3-channel 50 x 50
reconstruction with A from :func:`torchperiscope.transport.transport_operator` (4 x 4 sources per
patch, float32: a compressed Kronecker sum, built once -- "A given": its build time is reported
apart). Ground truth for the PSNR: the 100^2 scene area-averaged to 50^2.

Solvers, all on the same objective (same lambda, same normalization):

* ``tv_fista``: this package's defaults (``gram="auto"`` picks the plain path on the Kronecker sum);
* ``tv_fista, dense A + Gram``: the same on the explicit matrix, where the cost model picks the
  N x N Gram (its build is part of the setup);
* ``ista``: plain ISTA on the Kronecker sum;
* ``published``: the published settings -- FISTA with backtracking, up to 1100 iterations, on the
  full M x N matrix, 10 warm-started dual iterations per TV prox, no restart.

For each: the time to reach -- and stay within -- 0.1 dB of the reference PSNR (``tv_fista`` after
2000 iterations), including the solver's setup (power iteration, Gram), median over ``--repeats``
runs stopped at that iteration; then a batch of 8 photos against 1. Writes
``experiments/results/bench_solver.json`` and ``bench_solver.png``.

Usage: ``python experiments/bench_solver.py [--repeats 5] [--threads 2] [--lam 5.6e-4]``
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time
from pathlib import Path

import torch

from torchperiscope.geometry import Geometry, ScenePlane, Wall, area_resample
from torchperiscope.metrics import psnr
from torchperiscope.occluders import card
from torchperiscope.operators import Dense
from torchperiscope.simulate import add_noise, builtin_scene, simulate_photo
from torchperiscope.solvers import tv_fista
from torchperiscope.transport import transport_matrix, transport_operator

SCENE = dict(x=(0.021, 0.429), z=(0.136, 0.4445))
WALL = dict(depth=1.03, x=(0.521, 0.9582), z=(0.048, 0.4852))
POSE = torch.tensor([[0.52, 0.57, 0.30]], dtype=torch.float64)
RES, FINE, PHOTO = (50, 50), (100, 100), (126, 126)
RESULTS = Path(__file__).resolve().parent / "results"


def geometry(scene, wall=PHOTO) -> Geometry:
    return Geometry(ScenePlane(resolution=scene, **SCENE), Wall(resolution=wall, **WALL))


def photographs(n: int) -> tuple[torch.Tensor, torch.Tensor]:
    """``n`` photos (n, 3, 126, 126) float32 and their 50^2 truths: photo 0 is the ``shapes`` scene
    with seed 0 (the pipeline's), the others alternate ``rings`` / ``shapes`` with other noise."""
    ys, truths, clean = [], [], {}
    for i in range(n):
        name = "shapes" if i % 2 == 0 else "rings"
        gt = builtin_scene(name, FINE)[None]
        if name not in clean:
            clean[name] = simulate_photo(
                gt, geometry(FINE), card(0.05), POSE, photo_resolution=(1008, 1008), quadrature=8, snr_db=None
            ).clean
        y, _ = add_noise(clean[name], 45.0, torch.Generator().manual_seed(i))
        ys.append(y.float())
        truths.append(area_resample(gt, RES).float())
    return torch.cat(ys), torch.cat(truths)


def run(op, y, truth, lam, **kw):
    """Solve, recording the per-photo PSNR after each iteration (outside the timed part)."""
    trace = []
    kw = {"tol": 0.0, **kw}
    f, hist = tv_fista(op, y, lam, callback=lambda it, f, h: trace.append(psnr(f, truth)), **kw)
    elapsed = hist.setup_time + torch.tensor(hist.time, dtype=torch.float64).cumsum(0)
    return torch.stack(trace), elapsed, hist


def time_to_target(trace: torch.Tensor, elapsed: torch.Tensor, ref: float, tol: float = 0.1):
    """First iteration from which the PSNR stays within ``tol`` dB of ``ref``: (iterations, s) or None."""
    ok = (trace - ref).abs() <= tol
    bad = (~ok).nonzero()
    k = 0 if len(bad) == 0 else int(bad[-1]) + 1
    return None if k >= len(trace) else (k + 1, float(elapsed[k]))


def curve(elapsed: torch.Tensor, psnr_db: torch.Tensor, points: int = 150) -> tuple[list, list]:
    """The PSNR-against-time curve at about ``points`` log-spaced iterations (first and last kept),
    rounded to what the plot resolves: the JSON stays small enough to diff run to run."""
    n = elapsed.shape[0]
    idx = torch.unique(torch.logspace(0, torch.log10(torch.tensor(float(n))), points).round().long() - 1)
    return [float(f"{v:.4g}") for v in elapsed[idx].tolist()], [round(v, 3) for v in psnr_db[idx].tolist()]


def bench(args, ops, y_b, truth_b) -> dict:
    y, truth = y_b[:1], truth_b[:1]
    op = ops["kronecker"]
    trace, elapsed, hist = run(op, y, truth, args.lam, max_iter=args.ref_iters)
    ref = float(trace[-1, 0])
    print(f"reference PSNR after {args.ref_iters} iterations: {ref:.3f} dB")
    methods = {
        "tv_fista": ("kronecker", {"max_iter": args.ref_iters}),
        "tv_fista, dense A + Gram": ("dense", {"max_iter": args.ref_iters, "gram": "auto"}),
        "ista": ("kronecker", {"max_iter": args.ref_iters, "accelerate": False}),
        "published (FISTA + backtracking, dense A)": (
            "dense",
            {
                "max_iter": 1100,
                "gram": False,
                "step": "backtracking",
                "inner_iter": 10,
                "inner_tol": 0.0,
                "restart": False,
            },
        ),
    }
    results, curves = {}, {}
    for name, (which, kw) in methods.items():
        # the first run finds the iteration from which the PSNR stays in the band; the iterates are
        # deterministic, so the timed repeats stop there
        if name == "tv_fista":
            first = (trace, elapsed, hist)
        else:
            first = run(ops[which], y, truth, args.lam, **kw)
        tr, el, hi = first
        hit = time_to_target(tr[:, 0], el, ref)
        curves[name] = curve(el, tr[:, 0])
        times, setups, per_iter = [], [], []
        for _ in range(args.repeats if hit else 0):
            _, el_r, hi_r = run(ops[which], y, truth, args.lam, **{**kw, "max_iter": hit[0]})
            times.append(float(el_r[-1]))
            setups.append(hi_r.setup_time)
            per_iter.append(1e3 * statistics.median(hi_r.time))
        results[name] = {
            "operator": which,
            "gram": hi.gram,
            "iterations_run": hi.n_iter,
            "final_psnr_db": float(tr[-1, 0]),
            "iterations_to_target": hit[0] if hit else None,
            "psnr_at_target_db": float(tr[hit[0] - 1, 0]) if hit else None,
            "time_to_target_s": times,
            "median_time_to_target_s": statistics.median(times) if times else None,
            "median_setup_s": statistics.median(setups) if setups else hi.setup_time,
            "median_ms_per_iteration": statistics.median(per_iter)
            if per_iter
            else 1e3 * statistics.median(hi.time),
            "loadavg_1min": os.getloadavg()[0],
        }
        r = results[name]
        tt = r["median_time_to_target_s"]
        print(
            f"{name:44s} iters {r['iterations_to_target']}, to target "
            f"{tt if tt is not None else float('nan'):.3f} s (setup {r['median_setup_s']:.3f} s, "
            f"{r['median_ms_per_iteration']:.2f} ms/it), final {r['final_psnr_db']:.2f} dB, "
            f"load {r['loadavg_1min']:.1f}",
            flush=True,
        )

    # batch of 8 photos vs 1: each photo's reference is its converged PSNR (rel_change 1e-6, near the
    # float32 floor, to save the 2000 iterations); both runs get the iterations the slowest of the 8
    # needs to stay in its band
    tr_b, el_b, _ = run(op, y_b, truth_b, args.lam, max_iter=args.ref_iters, tol=1e-6)
    ref_b = tr_b[-1]
    k_fix = max(time_to_target(tr_b[:, i], el_b, float(ref_b[i]))[0] for i in range(len(y_b)))
    batch = {"iterations": k_fix, "reference_psnr_db": ref_b.tolist()}
    for label, (yy, tt) in {"1 photo": (y, truth), "8 photos": (y_b, truth_b)}.items():
        times = []
        for _ in range(args.repeats):
            t = time.perf_counter()
            f, _ = tv_fista(op, yy, args.lam, max_iter=k_fix, tol=0.0)
            times.append(time.perf_counter() - t)
        batch[label] = {
            "median_s": statistics.median(times),
            "times_s": times,
            "psnr_db": psnr(f, tt).tolist(),
        }
    batch["ratio_8_to_1"] = batch["8 photos"]["median_s"] / batch["1 photo"]["median_s"]
    batch["loadavg_1min"] = os.getloadavg()[0]
    print(
        f"batch, {k_fix} iterations: 1 photo {batch['1 photo']['median_s']:.3f} s, 8 photos "
        f"{batch['8 photos']['median_s']:.3f} s ({batch['ratio_8_to_1']:.2f} x)"
    )
    return {"reference_psnr_db": ref, "methods": results, "batch": batch, "curves": curves}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--threads", type=str, default="2", help="torch threads, e.g. 2 or 1,2")
    parser.add_argument(
        "--lam", type=float, default=5.6e-4, help="normalized TV weight (PSNR-best, fig5_fig7)"
    )
    parser.add_argument("--ref-iters", type=int, default=2000)
    parser.add_argument("--out", type=Path, default=RESULTS)
    args = parser.parse_args()
    load_before = os.getloadavg()
    y_b, truth_b = photographs(8)
    g = geometry(RES)
    out = {
        "config": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()},
        "machine": {
            "cpus": os.cpu_count(),
            "torch": torch.__version__,
            "platform": platform.platform(),
            "processor": platform.processor() or platform.machine(),
            "loadavg_before": load_before,
        },
        "runs": {},
    }
    for threads in (int(t) for t in args.threads.split(",")):
        torch.set_num_threads(threads)
        t0 = time.perf_counter()
        kron = transport_operator(g, card(0.05), POSE.float(), quadrature=4)
        t_kron = time.perf_counter() - t0
        t0 = time.perf_counter()
        dense = Dense(transport_matrix(g, card(0.05), POSE.float(), quadrature=4)[0], PHOTO, RES)
        t_dense = time.perf_counter() - t0
        print(
            f"\n{threads} thread(s): operator {kron!r} built in {t_kron:.3f} s, dense A in {t_dense:.3f} s; "
            f"load {os.getloadavg()[0]:.1f}"
        )
        res = bench(args, {"kronecker": kron, "dense": dense}, y_b, truth_b)
        res["operator"] = {
            "kronecker_terms": kron.n_terms,
            "kronecker_build_s": t_kron,
            "dense_build_s": t_dense,
        }
        out["runs"][str(threads)] = res
    out["machine"]["loadavg_after"] = os.getloadavg()
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "bench_solver.json").write_text(json.dumps(out, indent=1))

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(out["runs"]), figsize=(7 * len(out["runs"]), 4.5), squeeze=False)
    for ax, (threads, res) in zip(axes[0], out["runs"].items(), strict=True):
        ref = res["reference_psnr_db"]
        for name, (t, p) in res["curves"].items():
            ax.plot(t, p, label=name)
        ax.axhspan(ref - 0.1, ref + 0.1, color="0.85", label="reference +- 0.1 dB")
        ax.axvline(1.0, color="k", lw=0.8, ls=":", label="1 s target")
        ax.set_xscale("log")
        ax.set_xlabel("time incl. solver setup (s)")
        ax.set_ylabel("PSNR (dB)")
        ax.set_ylim(ref - 8, ref + 1.5)
        ax.set_title(f"3-channel 50x50 from 126x126, lambda={args.lam:g}, {threads} thread(s)", fontsize=9)
        ax.legend(loc="lower right", fontsize=7)
    fig.tight_layout()
    fig.savefig(args.out / "bench_solver.png", dpi=120)
    print(f"wrote {args.out / 'bench_solver.json'} and {args.out / 'bench_solver.png'}")
    print(f"load average before/after: {load_before[0]:.1f} / {out['machine']['loadavg_after'][0]:.1f}")


if __name__ == "__main__":
    main()
