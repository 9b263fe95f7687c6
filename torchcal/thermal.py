"""Thermal growth of the links: every link length grows with the measured temperature, ``dL = alpha L_0 dT``.

A robot warming up by a few kelvin grows: an aluminium arm (``alpha`` about 23e-6 / K) of 1.3 m reach by
30 um per kelvin. :class:`ThermalGrowth` changes the chain's *elementary values* -- every length elementary
of the robot's links that carries an error parameter (DH ``d`` and ``a``, URDF origin ``x y z``) -- per
sample, in proportion to its nominal length and to the sample's temperature above a reference:

    ``e_n = e + (T_n - T_ref) A alpha``,   ``A[l, k] = L_0,l`` for the lengths ``l`` of link group ``k``

with one coefficient ``thermal.alpha`` for the whole arm (one material; default) or one per link
(``per_link=True``: ``thermal.<link>``), in 1/K. It is linear in ``alpha``, so the LM identifies it with
the geometry (:mod:`torchcal.terms`: ``acts_on = "elementaries"``); the instrument and tool frames do not
grow (they belong to other bodies). The temperature comes per sample from the data
(``Measurements.temperature``, deg C, as the IPA laser-tracker files carry it) through ``context``;
``reference`` is the temperature at which the geometric parameters hold (the training data's mean
when built by name: ``calibrate(..., terms=("thermal",))``).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

from .kinematics import Chain
from .terms import ErrorTerm, as_context, register_term

__all__ = ["ThermalGrowth"]

_LENGTHS = ("tx", "ty", "tz")


class ThermalGrowth(ErrorTerm):
    """Link lengths growing linearly with the measured temperature (module docstring).

    Args:
        chain: the robot chain (its links' length elementaries grow; a link without one is left out).
        reference: ``T_ref``, deg C. per_link: one coefficient per link instead of one for the arm.
        scalar: the context key of the temperature (default ``"temperature"``).
    """

    acts_on = "elementaries"
    unit = "1/K"

    def __init__(self, chain: Chain, reference: float = 20.0, *, per_link: bool = False,
                 scalar: str = "temperature"):
        self.reference = float(reference)
        self.scalar = str(scalar)
        self.context_keys = (self.scalar,)
        groups: dict[str, list[tuple[str, float]]] = {}
        for link in chain.links:
            for el in link.elementaries:
                if el.kind in _LENGTHS and el.error is not None and el.joint is None and el.nominal != 0.0:
                    groups.setdefault(link.name if per_link else "alpha", []).append((el.error, el.nominal))
        if not groups:
            raise ValueError(f"ThermalGrowth: chain {chain.name!r} has no length elementary with an error parameter")
        self._groups = tuple((k, tuple(v)) for k, v in groups.items())
        self.names = tuple(f"thermal.{k}" for k, _ in self._groups)
        self._maps: dict = {}

    def _map(self, names: Sequence[str], dtype, device) -> torch.Tensor:
        """``A (P_chain, P)``: the nominal length of each growing error parameter of a chain with error names
        ``names``, in the column of its group (built once per chain, dtype and device)."""
        key = (tuple(names), dtype, str(device))
        if key not in self._maps:
            self._maps[key] = self._build_map(names, dtype, device)
        return self._maps[key]

    def _build_map(self, names: Sequence[str], dtype, device) -> torch.Tensor:
        A = torch.zeros(len(names), len(self._groups), dtype=dtype, device=device)
        index = {n: i for i, n in enumerate(names)}
        for k, (_, lengths) in enumerate(self._groups):
            for err, nominal in lengths:
                if err not in index:
                    raise ValueError(f"ThermalGrowth: the model's chain has no error parameter {err!r}")
                A[index[err], k] = nominal
        return A

    def elementary_basis(self, chain, q: torch.Tensor, context: dict | None = None) -> torch.Tensor:
        """``(B, N, P_chain, P)``: ``(T_n - T_ref) A`` for ``chain`` (the chain the instrument sees), m/K."""
        if context is None or self.scalar not in context:
            raise ValueError(f"ThermalGrowth needs the per-sample {self.scalar!r} (context={{{self.scalar!r}: (B, N)}})")
        dT = as_context(context, q, q.shape[:-1])[self.scalar] - self.reference
        return dT[..., None, None] * self._map(chain.error_names, q.dtype, q.device)

    def __repr__(self) -> str:
        return f"ThermalGrowth({list(self.names)}, reference={self.reference:g} degC)"


def _from_data(chain: Chain, data=None) -> ThermalGrowth:
    temperature = None if data is None else getattr(data, "temperature", None)
    if data is not None and temperature is None:
        raise ValueError(f"{data.source or 'data'}: the thermal term needs a per-sample temperature, which the data "
                         "do not hold (ipa: measurement_temperature; csv: temperature_degC)")
    return ThermalGrowth(chain, reference=20.0 if temperature is None else float(temperature.mean()))


register_term("thermal", _from_data)
