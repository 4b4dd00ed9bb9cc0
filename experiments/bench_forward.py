"""Forward-model benchmark: D11 at the published defaults (126 x 126 wall, 29 x 36 blocks, 6 x 6
sources per block, card + bar).

Measures the hard transport matrix's build time and peak memory, soft forward + backward of
0.5 |A(theta) f - y|^2 with respect to theta, the general (any-mesh) path on the same problem, and
a speed-against-error table for q = 1..8 sources per axis (error relative to q = 16). Then meshes
read from files (``load_mesh``: a 16-sided can, icospheres of 80 and 320 triangles, the chair
preset; the box kernel or the strips) on the localization's search model (16^2 patches x 32^2
pixels, 2 x 2 sources): soft transport forward and backward at the first search width (3 px) and at
0.5 px, and a hard render on 25^2 x 126^2 with 4 x 4 sources (the reconstruction's and the
simulation's path). Writes ``results/bench_forward.json`` and ``results/bench_forward.png``.

    python experiments/bench_forward.py [--quick]
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import resource
import warnings

import torch
from _common import RESULTS, machine, median_time, print_table, write_json

from torchperiscope.geometry import Geometry, ScenePlane, Wall
from torchperiscope.occluders import card_with_bar
from torchperiscope.transport import transport_matrix

G = Geometry(
    ScenePlane((0.021, 0.429), (0.136, 0.4445), (29, 36)),
    Wall(1.03, (0.521, 0.9582), (0.048, 0.4852), (126, 126)),
)
POSE = [[0.475, 0.570, 0.214]]


def _rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * resource.getpagesize() / 2**20


def _hwm_mb() -> float:
    """Peak resident memory of this process image (VmHWM; unlike ru_maxrss it is not inherited
    from the parent across fork + exec)."""
    with open("/proc/self/status") as f:
        return next(int(line.split()[1]) for line in f if line.startswith("VmHWM")) / 1024


def _peak_child(q, dtype_name, pose6, conn):
    """Run one hard build in a fresh process; send (seconds, peak MB above the baseline, A MB)."""
    import time

    dtype = getattr(torch, dtype_name)
    pose = torch.tensor([POSE[0] + ([0.0, 0.0, 0.0] if pose6 else [])], dtype=dtype)
    transport_matrix(G.with_resolution(wall=(9, 9)), card_with_bar(), pose, quadrature=1)  # warm code paths
    base = _rss_mb()
    t = time.perf_counter()
    A = transport_matrix(G, card_with_bar(), pose, quadrature=q)
    dt = time.perf_counter() - t
    peak = _hwm_mb() - base
    conn.send((dt, peak, A.numel() * A.element_size() / 2**20))


def peak_memory(q=6, dtype="float32", pose6=False):
    ctx = mp.get_context("spawn")
    a, b = ctx.Pipe()
    p = ctx.Process(target=_peak_child, args=(q, dtype, pose6, b))
    p.start()
    out = a.recv()
    p.join()
    return out


def _meshes(folder) -> dict:
    import trimesh

    from torchperiscope.occluders import chair, load_mesh

    shapes = {
        "can (16-sided, 5 cm)": trimesh.creation.cylinder(0.025, 0.05, sections=16),
        "icosphere, 80 faces": trimesh.creation.icosphere(1, 0.03),
        "icosphere, 320 faces": trimesh.creation.icosphere(2, 0.03),
    }
    out = {}
    for name, mesh in shapes.items():
        path = f"{folder}/{len(out)}.stl"
        mesh.export(path)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # the many-edges warning
            out[name] = load_mesh(path)
    out["chair preset (rotated)"] = chair(0.075)
    return out


def mesh_rows(reps: int) -> list[dict]:
    """Soft forward / backward on the search model and a hard render, per mesh (see the docs)."""
    import tempfile

    from torchperiscope.transport import render

    search = G.with_resolution(scene=(16, 16), wall=(32, 32))
    fine = G.with_resolution(scene=(25, 25), wall=(126, 126))
    f = torch.rand(1, 3, 25, 25, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    rows = []
    with tempfile.TemporaryDirectory() as folder:
        for name, occ in _meshes(folder).items():
            pose = [0.45, 0.55, 0.2] if name.startswith("chair") else [0.52, 0.57, 0.30]
            pose = torch.tensor([pose + [0.1, 0.2, 0.1]], dtype=torch.float64)
            row = dict(mesh=name, faces=occ.n_faces)
            for w in (3.0, 0.5):
                th = pose.clone().requires_grad_(True)
                t_f, A = median_time(
                    lambda w=w, th=th, o=occ: transport_matrix(
                        search, o, th, quadrature=2, visibility="soft", width=w
                    ),
                    reps,
                )
                t_b, _ = median_time(
                    lambda A=A, th=th: torch.autograd.grad(A.square().sum(), th, retain_graph=True), reps
                )
                row[f"soft_{w:g}px_fwd_s"], row[f"soft_{w:g}px_bwd_s"] = t_f, t_b
            row["hard_render_s"], _ = median_time(
                lambda occ=occ, pose=pose: render(f, fine, occ, pose, quadrature=4), max(1, reps // 2)
            )
            rows.append(row)
    return rows


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="fewer repeats, q up to 4 against q = 8")
    args = ap.parse_args()
    reps = 2 if args.quick else 5
    results = {"setup": "D11 126x126 wall, 29x36 blocks, card+bar at (0.475, 0.570, 0.214)"}

    rows = []
    for dtype in (torch.float32, torch.float64):
        pose = torch.tensor(POSE, dtype=dtype)
        t_hard, A = median_time(
            lambda pose=pose: transport_matrix(G, card_with_bar(), pose, quadrature=6), reps
        )
        f = torch.rand(1, G.N, 1, dtype=dtype, generator=torch.Generator().manual_seed(0))
        y = A @ f
        pose0 = pose + torch.tensor([[0.003, -0.004, 0.002]], dtype=dtype)

        def soft_fb(pose0=pose0, f=f, y=y):
            th = pose0.clone().requires_grad_(True)
            A2 = transport_matrix(G, card_with_bar(), th, quadrature=6, visibility="soft", width=1.0)
            (0.5 * ((A2 @ f - y) ** 2).sum()).backward()
            return th.grad

        t_soft, _ = median_time(soft_fb, reps)
        rows.append(dict(dtype=str(dtype).split(".")[1], hard_s=t_hard, soft_fb_s=t_soft))
    sec, peak, size = peak_memory(6, "float32")
    sec_g, peak_g, _ = peak_memory(6, "float32", pose6=True)
    results.update(
        dict(
            timings=rows,
            hard_build_fresh_process_s=sec,
            peak_mb=peak,
            A_mb=size,
            peak_over_A=peak / size,
            general_path_s=sec_g,
            general_peak_mb=peak_g,
        )
    )
    print(f"machine: {machine()}")
    print_table(rows, ["dtype", "hard_s", "soft_fb_s"], {"hard_s": ".3f", "soft_fb_s": ".3f"})
    print(
        f"hard A float32 in a fresh process: {sec:.3f} s, peak memory {peak:.0f} MB above baseline "
        f"= {peak / size:.2f} x the size of A ({size:.0f} MB)"
    )
    print(f"general (any mesh) path on the same problem: {sec_g:.2f} s, peak {peak_g:.0f} MB")

    qmax, qref = (4, 8) if args.quick else (8, 16)
    ref = transport_matrix(G, card_with_bar(), torch.tensor(POSE, dtype=torch.float64), quadrature=qref)
    table = []
    for q in range(1, qmax + 1):
        t, A = median_time(
            lambda q=q: transport_matrix(G, card_with_bar(), torch.tensor(POSE), quadrature=q), reps
        )
        err = float((A.double() - ref).norm() / ref.norm())
        table.append(dict(q=q, seconds=t, rel_error=err))
    results["speed_vs_error"] = table
    results["reference_q"] = qref
    print(f"\nspeed against error (float32, error vs q = {qref} in float64):")
    print_table(table, ["q", "seconds", "rel_error"], {"seconds": ".3f", "rel_error": ".2e"})
    rows = mesh_rows(3 if args.quick else 5)
    results["meshes"] = dict(
        setup="rotated by (0.1, 0.2, 0.1) rad; soft: 16^2 x 32^2, q 2 (forward, then the backward of "
        "sum A^2); hard: render of a 25^2 x 126^2 scene, q 4",
        rows=rows,
    )
    print("\nmeshes from files (medians):")
    cols = [
        "mesh",
        "faces",
        "soft_3px_fwd_s",
        "soft_3px_bwd_s",
        "soft_0.5px_fwd_s",
        "soft_0.5px_bwd_s",
        "hard_render_s",
    ]
    print_table(rows, cols, {c: ".3f" for c in cols[2:]})
    path = write_json("bench_forward.json", results)

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 3.5))
    ax.loglog([r["seconds"] for r in table], [r["rel_error"] for r in table], "o-")
    for r in table:
        ax.annotate(f"q={r['q']}", (r["seconds"], r["rel_error"]), textcoords="offset points", xytext=(4, 4))
    ax.set_xlabel("build time [s]")
    ax.set_ylabel(f"relative error vs q={qref}")
    ax.set_title("D11 transport: speed against error")
    ax.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    fig.savefig(RESULTS / "bench_forward.png", dpi=120)
    print(f"wrote {path} and {RESULTS / 'bench_forward.png'}")


if __name__ == "__main__":
    main()
