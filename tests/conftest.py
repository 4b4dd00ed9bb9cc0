"""Shared test fixtures: explicit seeded randomness, float64 by default in numerical checks."""

import pytest
import torch


@pytest.fixture
def gen() -> torch.Generator:
    """A seeded CPU generator; tests never touch the global RNG."""
    return torch.Generator().manual_seed(1234)
