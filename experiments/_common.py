"""Helpers shared by the experiment scripts: timing, machine description, result files."""

from __future__ import annotations

import json
import os
import platform
import statistics
import time
from pathlib import Path

import torch

RESULTS = Path(__file__).resolve().parent / "results"


def machine() -> str:
    """One line naming the machine the numbers were measured on."""
    return (
        f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
        f"torch {torch.__version__} ({torch.get_num_threads()} threads)"
    )


def median_time(fn, repeats: int = 5, warmup: int = 1) -> tuple[float, object]:
    """Median wall time of ``fn()`` over ``repeats`` calls (after ``warmup``), and its last result."""
    out = None
    for _ in range(warmup):
        out = fn()
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times), out


def write_json(name: str, data: dict, out: Path = RESULTS) -> Path:
    out.mkdir(parents=True, exist_ok=True)
    path = out / name
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps({"machine": machine(), **data}, indent=2, default=float))
    os.replace(tmp, path)
    return path


def print_table(rows: list[dict], cols: list[str], fmt: dict | None = None) -> None:
    fmt = fmt or {}
    print(" | ".join(f"{c:>12}" for c in cols))
    for r in rows:
        print(
            " | ".join(
                f"{format(r[c], fmt.get(c, '')):>12}" if not isinstance(r[c], str) else f"{r[c]:>12}"
                for c in cols
            )
        )
