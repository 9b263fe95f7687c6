"""Progress bars where a user waits: a tqdm bar on a terminal, none elsewhere (logs and CI get
torchcal's log lines instead). tqdm is imported only when a bar is shown."""

from __future__ import annotations

import sys

__all__ = ["progress_bar"]


def progress_bar(total: int, desc: str, enabled: bool | None = None):
    """A tqdm bar of ``total`` steps (``leave=False``), or None: ``enabled`` None shows it only when
    stderr is a terminal."""
    if enabled is None:
        enabled = sys.stderr.isatty()
    if not enabled:
        return None
    from tqdm.auto import tqdm

    return tqdm(total=total, desc=desc, leave=False)
