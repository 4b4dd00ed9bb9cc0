"""Benchmark: time for TV-FISTA (eq. 11) to reach the PSNR it has after 2000 iterations (+-0.1 dB).

Problem: a 126 x 126 wall, a 3-channel 50 x 50 scene, a card occluder. By default the transport is
an analytic stand-in built here (Lambertian ``D^2 / r^4`` kernel, 2 x 2 sources per patch, the
hard shadow of a 0.05 m card at (0.52, 0.57, 0.30) in the D11 geometry: dense, positive, smooth
between penumbra edges); ``--transport`` uses :func:`torchperiscope.transport.transport_matrix`
instead (quadrature 4). As in the paper's §5.1 the photos come from a finer (100 x 100) scene and
transport -- ``A_fine f_fine`` plus an ambient background (50 % of the mean signal, with a 10 %
gradient across the wall) plus white noise at 45 dB SNR -- and are reconstructed at 50 x 50
(ground truth: the fine scene averaged over 2 x 2 blocks).

Solvers, all on the same objective (same lambda, same normalization):

* ``tv_fista``: this package, Gram path (one N x N product per iteration), step 1/(1.05 L);
* ``ista``: the same without momentum (Gram path);
* ``published``: the published settings, FISTA with backtracking, up to 1100 iterations, on the
  full M x N matrix (no Gram), 10 warm-started dual iterations per TV prox.

For each, the time to reach -- and stay within -- 0.1 dB of the reference PSNR (``tv_fista`` after
2000 iterations), including setup (Gram, L), median over ``--repeats``; then a batch of 8 photos
against 1. Writes ``experiments/results/bench_solver.json`` and ``bench_solver.png``.

Usage: ``python experiments/bench_solver.py [--transport] [--repeats 3] [--threads 2]``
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

from torchperiscope.operators import Dense
from torchperiscope.solvers import tv_fista

WALL, SCENE, FINE = (126, 126), (50, 50), (100, 100)  # FINE: the grid the photos are simulated on
D = 1.03
SCENE_X, SCENE_Z = (0.021, 0.429), (0.136, 0.4445)
WALL_X, WALL_Z = (0.521, 0.9582), (0.048, 0.4852)
CARD, POSE = 0.05, (0.52, 0.57, 0.30)  # side (m); lower-left corner (x, y, z) in a plane of constant y
RESULTS = Path(__file__).resolve().parent / "results"


def standin_transport(scene: tuple[int, int] = SCENE, q: int = 2, chunk: int = 8) -> torch.Tensor:
    """Analytic card-occluder transport (M, N) float32: wall row 0 at the top, scene column 0 at
    the largest x (as seen from the wall, the convention of ``torchperiscope.transport``)."""
    (H, W), (h, w) = WALL, scene
    f32 = torch.float32
    px = WALL_X[0] + (torch.arange(W, dtype=f32) + 0.5) * (WALL_X[1] - WALL_X[0]) / W
    pz = WALL_Z[1] - (torch.arange(H, dtype=f32) + 0.5) * (WALL_Z[1] - WALL_Z[0]) / H
    bx, bz = (SCENE_X[1] - SCENE_X[0]) / w, (SCENE_Z[1] - SCENE_Z[0]) / h
    sub = (torch.arange(q, dtype=f32) + 0.5) / q
    sx = (SCENE_X[1] - (torch.arange(w, dtype=f32)[:, None] + sub) * bx).reshape(-1)  # (w q)
    sz = (SCENE_Z[1] - (torch.arange(h, dtype=f32)[:, None] + sub) * bz).reshape(-1)  # (h q)
    ratio = POSE[1] / D  # where a ray from the scene plane crosses the card's plane
    cx = sx + (px[:, None] - sx) * ratio  # (W, w q)
    cz = sz + (pz[:, None] - sz) * ratio  # (H, h q)
    in_x = ((cx >= POSE[0]) & (cx <= POSE[0] + CARD)).to(f32)
    in_z = ((cz >= POSE[2]) & (cz <= POSE[2] + CARD)).to(f32)
    dx2, dz2 = (px[:, None] - sx).square(), (pz[:, None] - sz).square()
    A = torch.empty(H, W, h, w, dtype=f32)
    for r0 in range(0, H, chunk):
        r = slice(r0, min(H, r0 + chunk))
        r2 = D**2 + dz2[r][:, None, :, None] + dx2[None, :, None, :]  # (rows, W, h q, w q)
        vis = 1 - in_z[r][:, None, :, None] * in_x[None, :, None, :]
        e = D**2 / r2.square() * vis * (bx * bz / q**2)
        A[r] = e.reshape(e.shape[0], W, h, q, w, q).sum((3, 5))
    return A.reshape(H * W, h * w)


def real_transport(scene: tuple[int, int] = SCENE) -> torch.Tensor:
    try:
        from torchperiscope.geometry import Geometry, ScenePlane, Wall
        from torchperiscope.occluders import card
        from torchperiscope.transport import transport_matrix
    except ImportError as err:
        raise SystemExit(f"--transport needs torchperiscope.transport.transport_matrix: {err}") from None
    geom = Geometry(
        scene=ScenePlane(x=SCENE_X, z=SCENE_Z, resolution=scene),
        wall=Wall(depth=D, x=WALL_X, z=WALL_Z, resolution=WALL),
    )
    A = transport_matrix(geom, card(CARD), torch.tensor([POSE]), quadrature=4, dtype=torch.float64)
    return A[0].float()


def test_scene(variant: int = 0) -> torch.Tensor:
    """A 3-channel 100 x 100 pattern of coloured blocks and a disc on a dark background (1, 3, 100, 100).

    Edges fall anywhere on the fine grid, so the 50 x 50 reconstruction grid does not match it.
    """
    h, w = FINE
    g = torch.Generator().manual_seed(variant)
    f = torch.full((3, h, w), 0.05)
    rr, cc = torch.meshgrid(torch.arange(h), torch.arange(w), indexing="ij")
    for _ in range(4):
        r0, c0 = torch.randint(0, h - 30, (2,), generator=g).tolist()
        dr, dc = torch.randint(15, 40, (2,), generator=g).tolist()
        f[:, r0 : r0 + dr, c0 : c0 + dc] = torch.rand(3, 1, 1, generator=g) * 0.9 + 0.1
    r0, c0 = torch.randint(20, h - 20, (2,), generator=g).tolist()
    f[:, (rr - r0) ** 2 + (cc - c0) ** 2 < 15**2] = torch.tensor([0.9, 0.8, 0.3])[:, None]
    return f[None]


def photograph(op: Dense, scene: torch.Tensor, seed: int, snr_db: float = 45.0) -> torch.Tensor:
    g = torch.Generator().manual_seed(1000 + seed)
    signal = op.apply(scene)
    ramp = torch.linspace(0.95, 1.05, WALL[1])
    clean = signal + 0.5 * signal.mean() * ramp
    sigma = float(clean.square().mean().sqrt()) * 10 ** (-snr_db / 20)
    return clean + sigma * torch.randn(clean.shape, generator=g)


def psnr(f: torch.Tensor, truth: torch.Tensor) -> torch.Tensor:
    """Per photo (B,): peak = the truth's maximum."""
    mse = (f - truth).square().flatten(1).mean(1)
    return 10 * torch.log10(truth.flatten(1).amax(1).square() / mse)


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


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--transport", action="store_true", help="use torchperiscope.transport (D11 card)")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--lam", type=float, default=2e-3, help="normalized TV weight (PSNR-best on a grid)")
    parser.add_argument("--ref-iters", type=int, default=2000)
    parser.add_argument("--out", type=Path, default=RESULTS)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    load_before = os.getloadavg()

    # photos from a 100 x 100 scene (as in the paper's 5.1), reconstructions at 50 x 50
    transport = real_transport if args.transport else standin_transport
    fine = torch.cat([test_scene(i) for i in range(8)])
    op_fine = Dense(transport(FINE), WALL, FINE)
    y_b = torch.cat([photograph(op_fine, fine[i : i + 1], seed=i) for i in range(8)])
    del op_fine
    truth_b = torch.nn.functional.avg_pool2d(fine, FINE[0] // SCENE[0])
    y, truth = y_b[:1], truth_b[:1]
    t0 = time.perf_counter()
    A = transport(SCENE)
    build_s = time.perf_counter() - t0
    op = Dense(A, WALL, SCENE)

    # reference: tv_fista after ref_iters iterations (PSNR of the one photo, averaged over channels)
    first_runs = {"tv_fista (Gram)": run(op, y, truth, args.lam, max_iter=args.ref_iters, gram=True)}
    ref = float(first_runs["tv_fista (Gram)"][0][-1, 0])
    print(
        f"transport: {'torchperiscope.transport' if args.transport else 'analytic stand-in'} "
        f"{tuple(A.shape)}, built in {build_s:.1f} s; lambda = {args.lam:g}; "
        f"reference PSNR after {args.ref_iters} iterations: {ref:.2f} dB"
    )

    methods = {
        "tv_fista (Gram)": {"max_iter": args.ref_iters, "gram": True},
        "ista (Gram)": {"max_iter": args.ref_iters, "gram": True, "accelerate": False},
        "published (FISTA+backtracking, plain)": {
            "max_iter": 1100,
            "gram": False,
            "step": "backtracking",
            "inner_iter": 10,  # Beck-Teboulle's code: 10 warm-started dual iterations per prox
            "inner_tol": 0.0,
        },
    }
    results, curves = {}, {}
    for name, kw in methods.items():
        # the first run finds the iteration from which the PSNR stays in the band; the iterates are
        # deterministic, so the timed repeats stop there
        trace, elapsed, hist = first_runs.get(name) or run(op, y, truth, args.lam, **kw)
        hit = time_to_target(trace[:, 0], elapsed, ref)
        curves[name] = (elapsed.tolist(), trace[:, 0].tolist())
        first = {"iterations_run": hist.n_iter, "final_psnr_db": float(trace[-1, 0])}
        times, setups, per_iter = [], [], []
        if hit:
            for _ in range(args.repeats):
                _, elapsed_r, hist_r = run(op, y, truth, args.lam, **{**kw, "max_iter": hit[0]})
                times.append(float(elapsed_r[-1]))
                setups.append(hist_r.setup_time)
                per_iter.append(1e3 * statistics.median(hist_r.time))
        else:
            setups, per_iter = [hist.setup_time], [1e3 * statistics.median(hist.time)]
        results[name] = {
            "iterations_to_target": hit[0] if hit else None,
            "time_to_target_s": times,
            "median_time_to_target_s": statistics.median(times) if times else None,
            "min_time_to_target_s": min(times) if times else None,
            "loadavg_1min": os.getloadavg()[0],
            "median_setup_s": statistics.median(setups),
            "median_ms_per_iteration": statistics.median(per_iter),
            "psnr_at_target_db": float(trace[hit[0] - 1, 0]) if hit else None,
            **first,
        }

    # batch of 8 photos vs 1: each photo's reference is its converged PSNR (rel_change 1e-6, near the
    # float32 floor, to save the 2000 iterations); both runs get the iterations the slowest of the 8
    # needs to stay in its band
    trace_b, elapsed_b, _ = run(op, y_b, truth_b, args.lam, max_iter=args.ref_iters, tol=1e-6, gram=True)
    ref_b = trace_b[-1]
    hits_b = [time_to_target(trace_b[:, i], elapsed_b, float(ref_b[i])) for i in range(len(y_b))]
    k_fix = max(hit[0] for hit in hits_b)
    batch = {"iterations": k_fix, "reference_psnr_db": ref_b.tolist()}
    for label, (yy, tt) in {"1 photo": (y, truth), "8 photos": (y_b, truth_b)}.items():
        times = []
        for _ in range(args.repeats):
            t = time.perf_counter()
            f, _ = tv_fista(op, yy, args.lam, max_iter=k_fix, tol=0.0, gram=True)
            times.append(time.perf_counter() - t)
        batch[label] = {
            "total_s": statistics.median(times),
            "min_s": min(times),
            "per_photo_s": statistics.median(times) / len(yy),
            "psnr_db": psnr(f, tt).tolist(),
        }

    print(f"\n{'method':38s} {'iters':>5s} {'to target (med/min)':>20s} {'setup':>6s} ", end="")
    print(f"{'ms/iter':>8s} {'final dB':>8s}")
    for name, r in results.items():
        tt, mn, its = r["median_time_to_target_s"], r["min_time_to_target_s"], r["iterations_to_target"]
        print(
            f"{name:38s} {its if its else '-':>5} {f'{tt:.2f} / {mn:.2f} s' if tt else 'not reached':>20s} "
            f"{r['median_setup_s']:5.2f}s {r['median_ms_per_iteration']:8.2f} {r['final_psnr_db']:8.2f}"
        )
    one, eight = batch["1 photo"], batch["8 photos"]
    print(
        f"\nbatch, {k_fix} iterations: 1 photo {one['total_s']:.2f} s, 8 photos {eight['total_s']:.2f} s "
        f"({eight['per_photo_s']:.2f} s per photo; k = iterations for all 8 to stay within 0.1 dB of "
        f"their converged PSNR)"
    )

    load_after = os.getloadavg()
    args.out.mkdir(parents=True, exist_ok=True)
    out = {
        "config": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()},
        "machine": {
            "cpus": os.cpu_count(),
            "torch_threads": torch.get_num_threads(),
            "torch": torch.__version__,
            "platform": platform.platform(),
            "loadavg_before": load_before,
            "loadavg_after": load_after,
        },
        "transport": {
            "source": "transport_matrix" if args.transport else "standin",
            "shape": list(A.shape),
            "build_s": build_s,
        },
        "reference_psnr_db": ref,
        "methods": results,
        "batch": batch,
    }
    (args.out / "bench_solver.json").write_text(json.dumps(out, indent=2))

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.5))
    for name, (t, p) in curves.items():
        ax.plot(t, p, label=name)
    ax.axhspan(ref - 0.1, ref + 0.1, color="0.85", label="reference +- 0.1 dB")
    ax.set_xscale("log")
    ax.set_xlabel("time incl. setup (s)")
    ax.set_ylabel("PSNR (dB)")
    lo = min(min(p) for _, p in curves.values())
    ax.set_ylim(max(lo, ref - 10), ref + 2)
    ax.set_title(f"3-channel 50x50 scene, 126x126 wall, lambda={args.lam:g}, {args.threads} threads")
    ax.legend(loc="lower right", fontsize=8)
    fig.tight_layout()
    fig.savefig(args.out / "bench_solver.png", dpi=120)
    print(f"wrote {args.out / 'bench_solver.json'} and {args.out / 'bench_solver.png'}")
    print(f"load average before/after: {load_before[0]:.1f} / {load_after[0]:.1f} on {os.cpu_count()} CPUs")


if __name__ == "__main__":
    main()
