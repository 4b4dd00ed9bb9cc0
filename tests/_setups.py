"""Small shared geometries for the tests (odd sizes: transposes and off-by-ones show)."""

from pathlib import Path

import torch

from torchperiscope.geometry import Geometry, ScenePlane, Wall

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
D11_SCENE = dict(x=(0.021, 0.429), z=(0.136, 0.4445))
D11_WALL = dict(depth=1.03, x=(0.521, 0.9582), z=(0.048, 0.4852))


def d11(scene=(7, 9), wall=(13, 11)) -> Geometry:
    return Geometry(ScenePlane(resolution=scene, **D11_SCENE), Wall(resolution=wall, **D11_WALL))


def pose(*xyz, dtype=torch.float64) -> torch.Tensor:
    return torch.tensor([xyz], dtype=dtype)
