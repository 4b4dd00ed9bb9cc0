"""Input validation shared by every public boundary.

One shape helper (:func:`check_shape`) in the manner of kornia's ``KORNIA_CHECK_SHAPE`` and a few
value checks. All raise :class:`PeriscopeError` (a ``ValueError``) whose message names the argument,
what was expected and what was found.
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Sequence

import torch

__all__ = [
    "PeriscopeError",
    "check_shape",
    "check_batch",
    "check_finite",
    "check_dtype",
    "check_positive",
    "check_range",
    "check_int",
    "as_batch",
]


class PeriscopeError(ValueError):
    """Bad input to torchperiscope: the message names the argument and what was expected."""


def check_shape(x: torch.Tensor, dims: Sequence[str | int], name: str) -> dict[str, int]:
    """Check ``x`` against named dimensions and return the sizes bound to the names.

    ``dims`` items are ints (that exact size), names (bound on first use, equal on later uses) or
    ``"*"`` (any size). Example: ``check_shape(photo, ["B", "C", "H", "W"], "photo")``.

    Every dimension must be non-empty (a batch of 0 photos, poses or channels is refused here,
    not deep inside a solver).

    Raises:
        PeriscopeError: ``photo: expected shape (B, C, H, W), got (3, 126, 126)``.
    """
    if not isinstance(x, torch.Tensor):
        raise PeriscopeError(f"{name}: expected a torch.Tensor, got {type(x).__name__}")
    spec = "(" + ", ".join(str(d) for d in dims) + ")"
    if x.ndim != len(dims):
        raise PeriscopeError(f"{name}: expected shape {spec}, got {tuple(x.shape)}")
    bound: dict[str, int] = {}
    for d, s in zip(dims, x.shape, strict=True):
        if isinstance(d, int):
            ok = s == d
        elif d == "*":
            ok = True
        elif d in bound:
            ok = bound[d] == s
        else:
            bound[d] = s
            ok = True
        if not ok:
            sizes = f" with {bound}" if bound else ""
            raise PeriscopeError(f"{name}: expected shape {spec}{sizes}, got {tuple(x.shape)}")
    if x.numel() == 0:
        raise PeriscopeError(f"{name}: expected shape {spec} with no empty dimension, got {tuple(x.shape)}")
    return bound


def check_batch(x: torch.Tensor, B: int, name: str, whose: str = "") -> None:
    """Raise unless ``x``'s leading (batch) size is 1 (broadcast) or ``B``; ``whose`` names what
    ``B`` counts, e.g. ``" (the pose batch)"``."""
    if x.shape[0] not in (1, B):
        allowed = "1" if B == 1 else f"1 or {B}"
        raise PeriscopeError(f"{name}: expected batch {allowed}{whose}, got {x.shape[0]}")


def check_finite(x: torch.Tensor, name: str) -> None:
    """Raise if ``x`` holds NaN or Inf, saying how many (or, on the meta device, no values at all)."""
    if x.device.type == "meta":
        raise PeriscopeError(
            f"{name}: a tensor on the meta device holds no values to compute with; expected one on "
            "the CPU or a GPU"
        )
    bad = ~torch.isfinite(x)
    if bool(bad.any()):
        n_nan = int(torch.isnan(x).sum())
        raise PeriscopeError(
            f"{name}: expected finite values, found {n_nan} NaN and {int(bad.sum()) - n_nan} Inf "
            f"among {x.numel()} entries"
        )


def check_dtype(dtype, name: str) -> torch.dtype:
    """Raise unless ``dtype`` is ``torch.float32`` or ``torch.float64``, the dtypes the model
    computes in (in half precision a transport matrix is off by up to 50 %: the penumbra's faint
    contrast is below its resolution)."""
    if dtype not in (torch.float32, torch.float64):
        raise PeriscopeError(f"{name}: expected torch.float32 or torch.float64, got {dtype!r}")
    return dtype


def check_positive(value: float, name: str, *, strict: bool = True) -> float:
    """Raise unless ``value`` is a finite number > 0 (``>= 0`` with ``strict=False``)."""
    v = float(value)
    if not math.isfinite(v) or (v <= 0 if strict else v < 0):
        raise PeriscopeError(f"{name}: expected a finite number {'>' if strict else '>='} 0, got {value!r}")
    return v


def check_int(
    value, name: str, minimum: int = 1, *, optional: bool = False, what: str = "an integer"
) -> int | None:
    """Raise unless ``value`` is an integer (not a bool) >= ``minimum`` (or None with
    ``optional``); return it as an int. ``what`` names it in the message (e.g. "a polynomial
    degree")."""
    if optional and value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < minimum:
        none = "None or " if optional else ""
        raise PeriscopeError(f"{name}: expected {none}{what} >= {minimum}, got {value!r}")
    return int(value)


def check_range(lo_hi: Sequence[float], name: str) -> tuple[float, float]:
    """Raise unless ``lo_hi`` is a pair of finite numbers with lo < hi."""
    try:
        lo, hi = (float(v) for v in lo_hi)
    except (TypeError, ValueError):
        raise PeriscopeError(f"{name}: expected a pair [lo, hi], got {lo_hi!r}") from None
    if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
        raise PeriscopeError(f"{name}: expected finite [lo, hi] with lo < hi, got [{lo}, {hi}]")
    return lo, hi


def as_batch(x: torch.Tensor, ndim: int, name: str) -> tuple[torch.Tensor, bool]:
    """Add a leading batch dimension when ``x`` has ``ndim - 1`` dims; return (x, was_unbatched)."""
    if isinstance(x, torch.Tensor) and x.ndim == ndim - 1:
        return x.unsqueeze(0), True
    return x, False
