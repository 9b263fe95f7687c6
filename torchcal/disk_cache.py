"""Results kept on disk between processes, keyed by their configuration and by the code that made them.

A command-line run starts a new process every time; what it recomputes from the same configuration
(a campaign's measurement and evaluation plans, say) can be read back instead. An entry is a dict of
tensors in one file named by the SHA-256 of ``(namespace, key, fingerprint)``, where the fingerprint
hashes the source of the modules that compute it and the torch version: edit the code and the old
entries are never read again. Writes are atomic (a temporary file, then a rename), so concurrent
processes see a whole entry or none; an entry that cannot be read is ignored and recomputed.

The fingerprint also holds what moves the last digits of the same code's results: the CPU
capability ATen dispatches to (``torch.backends.cpu.get_cpu_capability()``, e.g. AVX512 / AVX2 /
DEFAULT, and ``$ATEN_CPU_CAPABILITY`` as set) and the machine's architecture -- a plan computed
under AVX2 and served under another capability moved results by 4e-10 mm. The thread count is not
part of it: the plans stored here are computed on one intra-op thread whatever the caller's count
(:func:`torchcal.plan.one_thread`); a caller storing results computed on several threads must put
the count in its key.

Where: ``$TORCHCAL_CACHE`` if set (``off``, ``0`` or empty disables the cache), else
``$XDG_CACHE_HOME/torchcal`` or ``~/.cache/torchcal``. Nothing here knows what it stores.
"""

from __future__ import annotations

import hashlib
import logging
import os
import platform
import sys
import tempfile
from pathlib import Path

import torch

__all__ = ["cache_dir", "load", "save", "platform_key"]

log = logging.getLogger("torchcal")

_OFF = {"", "0", "off", "false", "no"}


def cache_dir() -> Path | None:
    """The cache folder, or None when ``$TORCHCAL_CACHE`` switches the cache off."""
    env = os.environ.get("TORCHCAL_CACHE")
    if env is not None:
        return None if env.strip().lower() in _OFF else Path(env)
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "torchcal"


def platform_key() -> str:
    """What, beside the code, decides the bits of a result: the CPU capability in use, the one asked
    for (``$ATEN_CPU_CAPABILITY``, as written) and the architecture."""
    asked = os.environ.get("ATEN_CPU_CAPABILITY")
    return "\0".join((torch.backends.cpu.get_cpu_capability(), "unset" if asked is None else f"env={asked}",
                      platform.machine()))


def _fingerprint(modules) -> str:
    h = hashlib.sha256(torch.__version__.encode())
    h.update(platform_key().encode())
    for name in modules:
        h.update(Path(sys.modules[name].__file__).read_bytes())
    return h.hexdigest()


def _path(namespace: str, key: str, modules) -> Path | None:
    root = cache_dir()
    if root is None:
        return None
    digest = hashlib.sha256(f"{namespace}\0{key}\0{_fingerprint(modules)}".encode()).hexdigest()
    return root / namespace / f"{digest}.pt"


def load(namespace: str, key: str, modules) -> dict | None:
    """The tensors saved under ``key`` by the same code (``modules``: the names of the modules that
    compute them, e.g. ``("torchcal.plan",)``), or None (absent, unreadable, or the cache is off)."""
    path = _path(namespace, key, modules)
    if path is None:
        return None
    try:
        if not path.is_file():
            return None
        entry = torch.load(path, weights_only=True)
    except Exception as exc:  # a folder we may not enter, a truncated or foreign file: recompute
        log.debug("cache entry %s unreadable (%s); recomputing", path, exc)
        return None
    return entry if isinstance(entry, dict) else None


def save(namespace: str, key: str, modules, tensors: dict) -> None:
    """Keep ``tensors`` (a dict of tensors) under ``key``. Nothing is lost when it cannot be written (a
    read-only or full disk: torch.save then raises RuntimeError, not OSError): the entry is skipped and
    its temporary file removed."""
    path = _path(namespace, key, modules)
    if path is None:
        return
    tmp = None
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=path.parent, suffix=".tmp", delete=False) as f:
            tmp = Path(f.name)
        torch.save({k: v.detach().cpu().clone() for k, v in tensors.items()}, tmp)
        os.replace(tmp, path)
        tmp = None
    except Exception as exc:
        log.debug("cache entry %s not written (%s)", path, exc)
    finally:
        if tmp is not None:
            try:
                tmp.unlink()
            except OSError:
                pass
