"""The one interface of everything with parameters in a calibration model: :class:`ParameterBlock`.

A :class:`~torchcal.model.CalibrationModel` is an objective made of parameter blocks (Theseus's idea: an
objective of cost functions over variables): the instrument frame's errors, the chain's geometric errors,
the tool frame's errors, a marker body's points (:mod:`torchcal.blocks`), and error terms
(:class:`ErrorTerm`). Every block

* names its parameters (``names``) and gives their SI units (``units``) and the nominal value of what each
  corrects (``nominal``: a link length for its length error, 0 for a term's coefficient);
* says where it enters the forward model (``acts_on``), and with which map, linear in its parameters
  ``theta (P,)`` so that one batched solver identifies every block at once:

  - ``"elementaries"``: the chain's elementary values (link lengths, offsets, frame translations and
    rotations). The structural blocks set them directly (``e[columns] = theta``); an elementary *term*
    changes them per sample, ``e_n = e + elementary_basis(chain, q, context) @ theta``, ``(B, N, P_chain,
    P)`` over the error parameters of ``chain`` (the chain the instrument sees): thermal growth of the
    links (:mod:`torchcal.thermal`);
  - ``"joints"``: a correction of the joint values, ``q_actual = q + basis(q, context) @ theta``,
    ``basis (..., n_joints, P)`` (compliance, gear harmonics, a drift with temperature); a fixed, learned
    correction may add ``joint_offset(q) (..., n_joints)`` (no parameters);
  - ``"point"``: the measured point(s): a marker body's points in the tip frame, or a fixed Cartesian
    offset ``cartesian_offset(q) (..., 3)`` m in the robot base frame (a learned residual; no parameters);

* names the per-sample measured scalars it needs (``context_keys``, e.g. ``("temperature",)``): the model
  refuses a prediction without them, and a simulation passes them in the same ``context``;
* is *simulated* by the same map: :func:`torchcal.simulate.measure` predicts with the model at the block's
  true values and the simulated context (a campaign's temperature profile, say), so a new block needs no
  simulator of its own;
* says whether a URDF can hold it (``exportable``: the geometry and the tool frame; a term cannot).

The model builds the Jacobian columns of a block from the kernels' Jacobians: the elementary columns
themselves for the structural blocks, ``J_q @ basis`` for joint terms, ``J_e @ elementary_basis`` for
elementary terms.

A new term is one new file: subclass :class:`ErrorTerm`, implement the map of its kind, and register a
builder with :func:`register_term` so that ``calibrate(..., terms=("name",))`` and the command line's
``--term name`` find it.
"""

from __future__ import annotations

from collections.abc import Callable

import torch

__all__ = ["ParameterBlock", "ErrorTerm", "ACTS_ON", "register_term", "term_builder", "TERM_BUILDERS", "as_context"]

ACTS_ON = ("joints", "elementaries", "point")


def as_context(context: dict | None, like: torch.Tensor, shape) -> dict | None:
    """Per-sample measured scalars ``{name: values}`` as tensors in ``like``'s dtype on its device, each viewed as
    ``shape`` (``(B, N)``: an ``(N,)`` vector is shared by the problems); None stays None. The one conversion of
    a ``context`` (the model, identify, the reports and the terms use it)."""
    if context is None:
        return None
    return {k: torch.as_tensor(v, dtype=like.dtype, device=like.device).expand(shape) for k, v in context.items()}


class ParameterBlock:
    """Base of every block of parameters of a calibration model (module docstring).

    Attributes:
        names: the block's parameters (``()`` for a fixed, learned term).
        acts_on: ``"elementaries" | "joints" | "point"``.
        context_keys: the per-sample measured scalars the block needs.
        unit: the unit of every parameter in reports (``"rad"``, ``"m"``, ``"1/K"``, ...), unless
            :attr:`units` says per parameter.
        exportable: whether a URDF can hold it.
        role: ``"geometry"`` (the chain), ``"setup"`` (instrument and tool frames, marker points) or
            ``"term"``.
    """

    names: tuple[str, ...] = ()
    acts_on: str = "joints"
    context_keys: tuple[str, ...] = ()
    unit: str = "rad"
    exportable: bool = False
    role: str = "term"

    @property
    def label(self) -> str:
        """How reports name the block (RESULT.json's ``block``): its class name unless it says otherwise."""
        return type(self).__name__

    @property
    def units(self) -> tuple[str, ...]:
        """The SI unit of each parameter."""
        return (self.unit,) * len(self.names)

    def nominal(self, dtype=torch.float64, device=None) -> torch.Tensor:
        """``(P,)`` SI: the nominal value of what each parameter corrects (0 where it is a coefficient)."""
        return torch.zeros(len(self.names), dtype=dtype, device=device)


class ErrorTerm(ParameterBlock):
    """Base of every error term: a block beyond the geometry and the setup, with the map of its kind."""

    def basis(self, q: torch.Tensor, context: dict | None = None) -> torch.Tensor:
        """Joint terms: ``(..., n_joints, P)``, the joint correction per unit parameter at readings ``q (..., n)``."""
        return q.new_zeros(q.shape + (0,))

    def correction(self, q: torch.Tensor, theta: torch.Tensor, context: dict | None = None) -> torch.Tensor:
        """Joint terms: the correction ``basis(q, context) @ theta``, ``(..., n_joints)`` rad, for ``theta (..., P)``."""
        return (self.basis(q, context) @ theta.unsqueeze(-1))[..., 0]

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
