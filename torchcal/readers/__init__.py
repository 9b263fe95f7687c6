"""Readers and writers of measurement files; each produces SI :class:`~torchcal.measurements.Measurements`.

Formats (:data:`FORMATS`):

* ``csv``: torchcal's own CSV (:mod:`torchcal.readers.csv`: ``<joint>_deg``/``<joint>_mm``, ``x_mm`` ...);
* ``ipa``: the IPA UR10 laser-tracker files (``;``, decimal commas, 6D poses; :mod:`.ipa`);
* ``mocap``: the TIAGo Qualisys files (4 marker points; :mod:`.mocap`).

``read_measurements("ipa:data/real/ipa_ur10/Series_C/measurements_random_poses.csv")`` picks the reader by
the ``FORMAT:PATH`` spec.
"""

from __future__ import annotations

from pathlib import Path

from ..measurements import Measurements
from .csv import read_csv, write_csv
from .ipa import read_ipa, write_ipa
from .mocap import read_mocap, write_mocap

__all__ = ["FORMATS", "read_measurements", "write_measurements", "read_csv", "write_csv", "read_ipa",
           "write_ipa", "read_mocap", "write_mocap"]

FORMATS = ("csv", "ipa", "mocap")
_READERS = {"csv": read_csv, "ipa": read_ipa, "mocap": read_mocap}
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
    """Write ``meas`` to ``FORMAT:PATH`` (FORMAT in :data:`FORMATS`); returns the path."""
    fmt, path = _split(spec)
    return _WRITERS[fmt](meas, path)
