"""The structural parameter blocks of a calibration model: the geometry, the instrument and tool frames, a
marker body's points.

They are :class:`~torchcal.terms.ParameterBlock` s like every error term, with the one difference that they
set elementary values of the chain the instrument sees (``instrument link -> chain -> tool link``,
:meth:`~torchcal.measurement_setup.MeasurementSetup.wrap`) directly instead of through a basis:

* :class:`ElementaryErrors` -- the error parameters of a group of that chain's links: the robot's own links
  (``role = "geometry"``), the instrument link or the tool link (``role = "setup"``); their columns of the
  wrapped chain's error vector are :attr:`ElementaryErrors.columns`;
* :class:`MarkerPoints` -- the ``K`` points of a marker body in the tip frame (``marker<k>.x .y .z``), which
  the model puts, one marker at a time, in the tool link's placeholder point.

:func:`model_blocks` splits a wrapped chain into these blocks by link name (``"instrument"``, ``"tool"``,
``"marker"``: the names :class:`~torchcal.measurement_setup.MeasurementSetup` and the chain builders give
those links); the model then appends its terms.
"""

from __future__ import annotations

import torch

from .kinematics import Chain
from .measurement_setup import MARKER_PLACEHOLDER, MeasurementSetup
from .terms import ParameterBlock

__all__ = ["ElementaryErrors", "MarkerPoints", "model_blocks"]

_SETUP_LINKS = ("instrument", "tool")


class ElementaryErrors(ParameterBlock):
    """The error parameters of some links of a wrapped chain (module docstring).

    Args:
        label: ``"instrument"``, ``"geometry"`` or ``"tool"``.
        wrapped: the chain the instrument sees.
        names: the block's parameters, each an error parameter of ``wrapped`` (in its order).
    """

    acts_on = "elementaries"

    exportable = True  # export_urdf writes the robot, its tool and the instrument's frame as links

    def __init__(self, label: str, wrapped: Chain, names: tuple[str, ...]):
        self._label = label
        self.role = "setup" if label in _SETUP_LINKS else "geometry"
        self.names = tuple(names)
        index = {n: i for i, n in enumerate(wrapped.error_names)}
        self.columns = tuple(index[n] for n in self.names)
        rotation = dict(zip(wrapped.error_names, wrapped.param_is_rotation))
        self._units = tuple("rad" if rotation[n] else "m" for n in self.names)
        carried = {e.error: e.nominal for e in wrapped.elementaries if e.error is not None}
        self._nominal = tuple(carried[n] for n in self.names)

    @property
    def label(self) -> str:
        return self._label

    @property
    def units(self) -> tuple[str, ...]:
        return self._units

    def nominal(self, dtype=torch.float64, device=None) -> torch.Tensor:
        """``(P,)``: the nominal value of the elementary each parameter corrects, m or rad."""
        return torch.tensor(self._nominal, dtype=dtype, device=device)

    def __repr__(self) -> str:
        return f"ElementaryErrors({self.label!r}, {len(self.names)} parameters)"


class MarkerPoints(ParameterBlock):
    """A marker body's points in the tip frame, ``marker<k>.x .y .z`` m (module docstring)."""

    acts_on = "point"
    unit = "m"
    role = "setup"
    label = "markers"
    exportable = True  # one fixed link per marker point

    def __init__(self, setup: MeasurementSetup):
        self.setup = setup
        self.names = setup.marker_names()

    def nominal(self, dtype=torch.float64, device=None) -> torch.Tensor:
        """``(3 K,)``: the nominal marker points, m, marker by marker."""
        return self.setup.marker_nominal(dtype).reshape(-1).to(device)

    def __repr__(self) -> str:
        return f"MarkerPoints({self.setup.n_markers} markers)"


def model_blocks(wrapped: Chain, setup: MeasurementSetup) -> tuple[ParameterBlock, ...]:
    """The structural blocks of ``wrapped`` (the chain ``setup`` wraps), in the model's parameter order:
    instrument frame, geometry, tool frame, marker points -- each only where it has parameters."""
    groups: dict[str, list[str]] = {"instrument": [], "geometry": [], "tool": []}
    for link in wrapped.links:
        label = link.name if link.name in _SETUP_LINKS else "geometry"
        groups[label] += [e.error for e in link.elementaries
                          if e.error is not None and e.error not in MARKER_PLACEHOLDER]
    blocks: list[ParameterBlock] = [ElementaryErrors(k, wrapped, tuple(v)) for k, v in groups.items() if v]
    if setup.marker_names():
        blocks.append(MarkerPoints(setup))
    return tuple(blocks)
