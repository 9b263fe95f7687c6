"""The interface of an error term: a block of parameters of a :class:`~torchcal.model.CalibrationModel`.

A calibration model is the chain's geometric errors, the instrument and tool frames' errors, and error
terms. Every term is an :class:`ErrorTerm`: it names its parameters, says where it acts on the forward
model and which per-sample measured scalars (``context``) it needs, and provides the one map of its kind,
linear in its parameters ``theta (P,)`` so that the same batched solver identifies it with the geometry:

* ``acts_on = "joints"``: a correction of the joint values, ``q_actual = q + basis(q, context) @ theta``,
  ``basis (..., n_joints, P)`` (compliance, gear harmonics, a drift with temperature); a fixed, learned
  correction may add ``joint_offset(q) (..., n_joints)`` (no parameters);
* ``acts_on = "elementaries"``: a change of the chain's elementary values (link lengths, offsets) per
  sample, ``e_n = e + elementary_basis(chain, q, context) @ theta``, ``(B, N, P_chain, P)`` over the
  error parameters of ``chain`` (the chain the instrument sees) -- thermal growth of the links
  (:mod:`torchcal.thermal`);
* ``acts_on = "point"``: a fixed Cartesian offset of the measured point(s), ``cartesian_offset(q)
  (..., 3)`` m in the robot base frame (a learned residual; no parameters).

The model builds the Jacobian columns of a term from the kernels' Jacobians: ``J_q @ basis`` for joint
terms, ``J_e @ elementary_basis`` for elementary terms. A term that cannot be written in a URDF says so
with ``exportable = False`` (the default: only the geometry is exported). Parameter units are ``unit``
(rad by default -- a joint correction per unit of its regressor -- ``"1/K"`` for a thermal expansion
coefficient).

A new term is one new file: subclass :class:`ErrorTerm`, implement the map of its kind, and register a
builder with :func:`register_term` so that ``calibrate(..., terms=("name",))`` and the command line's
``--term name`` find it.
"""

from __future__ import annotations

from collections.abc import Callable

import torch

__all__ = ["ErrorTerm", "ACTS_ON", "register_term", "term_builder", "TERM_BUILDERS"]

ACTS_ON = ("joints", "elementaries", "point")


class ErrorTerm:
    """Base of every error term (module docstring).

    Attributes:
        names: the term's parameters (``()`` for a fixed, learned term).
        acts_on: ``"joints" | "elementaries" | "point"``.
        context_keys: the per-sample measured scalars the term needs (e.g. ``("temperature",)``).
        unit: the unit of its parameters in reports (``"rad"``, ``"1/K"``, ...).
        exportable: whether a URDF can hold it.
    """

    names: tuple[str, ...] = ()
    acts_on: str = "joints"
    context_keys: tuple[str, ...] = ()
    unit: str = "rad"
    exportable: bool = False

    def basis(self, q: torch.Tensor, context: dict | None = None) -> torch.Tensor:
        """Joint terms: ``(..., n_joints, P)``, the joint correction per unit parameter at readings ``q (..., n)``."""
        return q.new_zeros(q.shape + (0,))

    def joint_offset(self, q: torch.Tensor) -> torch.Tensor | None:
        """A fixed joint correction ``(..., n_joints)`` rad (learned terms), or None."""
        return None

    def elementary_basis(self, chain, q: torch.Tensor, context: dict | None = None) -> torch.Tensor:
        """Elementary terms: ``(B, N, P_chain, P)``, the change of ``chain``'s error parameters per unit parameter
        at each sample (``q (B, N, n)``)."""
        raise NotImplementedError(f"{type(self).__name__} acts on {self.acts_on}, not on elementary values")

    def cartesian_offset(self, q: torch.Tensor) -> torch.Tensor | None:
        """A fixed Cartesian offset ``(..., 3)`` m of the measured point(s) in the base frame, or None."""
        return None

    def to(self, device=None, dtype=None) -> ErrorTerm:
        """The same term on ``device`` / in ``dtype`` (terms holding tensors override this)."""
        return self


TERM_BUILDERS: dict[str, Callable] = {}


def register_term(name: str, builder: Callable) -> None:
    """Make ``builder(chain, data) -> ErrorTerm`` known as ``name`` (``calibrate(..., terms=(name,))``,
    ``--term name``); ``data`` are the training :class:`~torchcal.measurements.Measurements` (for a
    reference value of a measured scalar) or None."""
    TERM_BUILDERS[str(name)] = builder


def term_builder(name: str) -> Callable:
    """The builder registered as ``name``; ValueError naming the registered ones otherwise."""
    if name not in TERM_BUILDERS:
        raise ValueError(f"unknown error term {name!r}; registered terms: {sorted(TERM_BUILDERS)}")
    return TERM_BUILDERS[name]
