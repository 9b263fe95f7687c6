"""Readers and writers of measurement files; each produces SI :class:`~torchcal.measurements.Measurements`.

Formats (:data:`FORMATS`):

* ``csv``: torchcal's own CSV (:mod:`torchcal.readers.csv`: ``<joint>_deg``/``<joint>_mm``, ``x_mm`` ...;
  fixed-point data: a ``point_id`` column and a ``<stem>.distances.csv`` sidecar);
* ``ipa``: the IPA UR10 laser-tracker files (``;``, decimal commas, 6D poses; :mod:`.ipa`);
* ``mocap``: the TIAGo Qualisys files (4 marker points; :mod:`.mocap`);
* ``mukca``: the MUKCa ball-in-socket recordings, a placement folder or a unit folder of them (fixed-point
  data, no instrument; :mod:`.mukca`). Read only: write such data with ``csv``.

``read_measurements("ipa:data/real/ipa_ur10/Series_C/measurements_random_poses.csv")`` picks the reader by
the ``FORMAT:PATH`` spec (``mukca:data/real/mukca/data/panda_2``: PATH a folder).
"""

from __future__ import annotations

from pathlib import Path

from ..measurements import Measurements
from .csv import read_csv, write_csv
from .ipa import read_ipa, write_ipa
from .mocap import read_mocap, write_mocap
from .mukca import read_mukca

__all__ = ["FORMATS", "read_measurements", "write_measurements", "read_csv", "write_csv", "read_ipa",
           "write_ipa", "read_mocap", "write_mocap", "read_mukca"]

FORMATS = ("csv", "ipa", "mocap", "mukca")
_READERS = {"csv": read_csv, "ipa": read_ipa, "mocap": read_mocap, "mukca": read_mukca}
_WRITERS = {"csv": write_csv, "ipa": write_ipa, "mocap": write_mocap}


def _split(spec: str) -> tuple[str, str]:
    """``(format, path)`` of a ``FORMAT:PATH`` spec; ValueError naming the valid formats otherwise."""
    if not isinstance(spec, str):
        raise TypeError(f"spec must be a string FORMAT:PATH, got {type(spec).__name__}")
    fmt, sep, path = spec.partition(":")
    if not sep or not path:
        raise ValueError(f"measurement spec {spec!r} must be FORMAT:PATH with FORMAT one of {FORMATS}, "
                         f"e.g. 'ipa:measurements.csv'")
    fmt = fmt.strip().lower()
    if fmt not in FORMATS:
        raise ValueError(f"unknown measurement format {fmt!r} in {spec!r}; valid formats are {FORMATS}")
    return fmt, path


def read_measurements(spec: str) -> Measurements:
    """Read ``FORMAT:PATH`` (FORMAT in :data:`FORMATS`) into SI :class:`Measurements`."""
    fmt, path = _split(spec)
    return _READERS[fmt](path)


def write_measurements(meas: Measurements, spec: str) -> Path:
    """Write ``meas`` to ``FORMAT:PATH`` (FORMAT in :data:`FORMATS` but ``mukca``, which is read only);
    returns the path."""
    fmt, path = _split(spec)
    if fmt not in _WRITERS:
        raise ValueError(f"measurement spec {spec!r}: the {fmt} format is read only; write with one of "
                         f"{tuple(_WRITERS)} (fixed-point data: csv, with its .distances.csv sidecar)")
    return _WRITERS[fmt](meas, path)
