"""Deterministic low-discrepancy points for screening searches and multistarts."""

from __future__ import annotations

import numpy as np

#: one prime base per dimension
PRIMES = (2, 3, 5, 7, 11, 13, 17, 19, 23, 29, 31, 37, 41, 43, 47)


def halton(count: int, dim: int, seed: int) -> np.ndarray:
    """Halton points in [0, 1)^dim with a seeded Cranley–Patterson shift: (count, dim)."""
    if dim > len(PRIMES):
        raise ValueError(f"halton: at most {len(PRIMES)} dimensions")
    idx = np.arange(1, count + 1)
    out = np.zeros((count, dim))
    for j, base in enumerate(PRIMES[:dim]):
        k, f = idx.copy(), 1.0
        while np.any(k > 0):
            f /= base
            out[:, j] += f * (k % base)
            k //= base
    return (out + np.random.default_rng(seed).random(dim)) % 1.0
