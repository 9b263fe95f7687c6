"""Exceptions and input checks used at torchcal's public boundary.

Every check names the argument, says what was expected and what came, so a
notebook user can fix the call without reading the source. The exception
classes subclass the built-in ones (``ValueError``/``TypeError``), so
``except ValueError`` keeps working.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence

import torch

__all__ = [
    "ShapeError",
    "NonFiniteError",
    "UnknownParameterError",
    "JointLimitError",
    "UnreachableError",
    "IdentifiabilityError",
    "check_floating",
    "check_same_dtype",
    "check_last_dim",
    "check_finite",
    "check_names",
    "check_choice",
]


class ShapeError(ValueError):
    """A tensor has the wrong shape."""


class NonFiniteError(ValueError):
    """A tensor holds NaN or Inf where finite numbers are required."""


class UnknownParameterError(KeyError, ValueError):
    """A parameter name is not one of the model's error parameters."""

    def __str__(self) -> str:  # KeyError quotes its message; keep it readable
        return str(self.args[0]) if self.args else ""


class JointLimitError(ValueError):
    """Joint angles lie outside the joint limits."""


class UnreachableError(ValueError):
    """A target point cannot be reached by the robot."""


class IdentifiabilityError(ValueError):
    """An identification problem is degenerate (too few equations, rank deficient)."""


_HALF = (torch.float16, torch.bfloat16)


def check_floating(name: str, x: torch.Tensor) -> torch.Tensor:
    """Raise TypeError unless ``x`` is a float32 or float64 tensor (half precision is refused:
    ~3 significant digits cannot hold sub-millimetre positions on metre-long links)."""
    if not isinstance(x, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(x).__name__}")
    if not x.is_floating_point():
        raise TypeError(
            f"{name} must be a floating-point tensor (float64 recommended), got {x.dtype}; "
            f"convert with {name}.to(torch.float64)"
        )
    if x.dtype in _HALF:
        digits = "~3" if x.dtype == torch.float16 else "~2"
        raise TypeError(
            f"{name} is {x.dtype}: {str(x.dtype).removeprefix('torch.')} has {digits} significant digits; "
            f"use float64 (or float32): {name}.to(torch.float64)"
        )
    return x


def check_same_dtype(names: Sequence[str], *xs: torch.Tensor) -> None:
    """Raise TypeError unless the tensors ``xs`` (named ``names``) share one dtype."""
    dtypes = [x.dtype for x in xs]
    if len(set(dtypes)) > 1:
        target = torch.float64 if torch.float64 in dtypes else dtypes[0]
        given = " but ".join(f"{n} is {d}" for n, d in zip(names, dtypes))
        fix = ", ".join(f"{n}.to({target})" for n, d in zip(names, dtypes) if d != target)
        raise TypeError(f"{given}; use one dtype (float64 recommended): {fix}")


def check_last_dim(name: str, x: torch.Tensor, size: int, what: str = "") -> torch.Tensor:
    """Raise ShapeError unless ``x`` has shape ``(..., size)``."""
    if x.ndim == 0 or x.shape[-1] != size:
        hint = f" ({what})" if what else ""
        raise ShapeError(f"{name} must have shape (..., {size}){hint}, got {tuple(x.shape)}")
    return x


def check_finite(name: str, x: torch.Tensor) -> torch.Tensor:
    """Raise NonFiniteError if ``x`` holds NaN or Inf, saying where."""
    bad = ~torch.isfinite(x)
    if bool(bad.any()):
        idx = tuple(int(i) for i in bad.nonzero()[0])
        raise NonFiniteError(
            f"{name} holds {int(bad.sum())} non-finite value(s) (NaN/Inf), first at index {idx}"
        )
    return x


def check_names(name: str, given: Iterable[str], valid: Sequence[str]) -> list[str]:
    """Return ``given`` as a list; raise UnknownParameterError for names not in ``valid``."""
    given = [given] if isinstance(given, str) else list(given)
    unknown = [g for g in given if g not in valid]
    if unknown:
        raise UnknownParameterError(
            f"{name}: unknown parameter name(s) {unknown}; valid names are {list(valid)}"
        )
    if len(set(given)) != len(given):
        dup = sorted({g for g in given if given.count(g) > 1})
        raise ValueError(f"{name}: parameter name(s) {dup} given more than once")
    return given


def check_choice(name: str, value, choices) -> None:
    """Raise ValueError unless ``value`` is one of ``choices``, listing them."""
    if value not in choices:
        raise ValueError(f"{name} must be one of {tuple(choices)}, got {value!r}")
