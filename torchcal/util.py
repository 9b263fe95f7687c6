"""Small helpers with no calibration meaning: seeds derived from their purpose, one torch thread in a block,
the k-fold split."""

from __future__ import annotations

import contextlib
import hashlib
import json

import torch

__all__ = ["derive_seed", "one_thread", "kfold"]


def derive_seed(*parts) -> int:
    """A 63-bit seed from any JSON-able parts (config, trial index, purpose): order-independent of
    execution, so parallel and serial runs draw the same numbers."""
    h = hashlib.sha256(json.dumps(parts, sort_keys=True, default=str).encode()).digest()
    return int.from_bytes(h[:8], "little") >> 1


@contextlib.contextmanager
def one_thread():
    """Run torch on one intra-op thread inside the block (restored after); also a decorator.

    The planning solves are many tiny batched ops (3x3 solves and products on a few hundred rows):
    threads gain nothing there, and on a machine whose other cores are busy every parallel region
    can cost a scheduler time slice (~8 ms measured on a loaded 2-core machine, per op). The
    results do not depend on the thread count (each row is computed by the same kernel).
    """
    n = torch.get_num_threads()
    if n == 1:
        yield
        return
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(n)


def kfold(n: int, folds: int, seed: int) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """``folds`` (train, test) index pairs of ``n`` samples: a permutation drawn with ``seed`` cut into
    ``folds`` test sets of ``n // folds`` samples each; the ``n % folds`` samples left over are in every
    training set (so all training sets have the same size and stack into one batch)."""
    g = torch.Generator().manual_seed(seed)
    perm = torch.randperm(n, generator=g, device=g.device)
    size = n // folds
    return [(torch.cat([perm[:k * size], perm[(k + 1) * size:]]), perm[k * size:(k + 1) * size]) for k in range(folds)]
