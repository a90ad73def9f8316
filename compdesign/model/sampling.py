"""Deterministic low-discrepancy points: Halton for screening searches and multistarts, Sobol for sweeps."""

from __future__ import annotations

from pathlib import Path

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


#: bits of every Sobol coordinate (scipy.stats.qmc.Sobol's default): points are multiples of 2^-30
SOBOL_BITS = 30
#: the Joe–Kuo direction numbers (docs/references.md §13) as scipy ships them, relative to its package
SOBOL_DIRECTIONS = ("stats", "_sobol_direction_numbers.npz")


def sobol(count: int, dim: int, seed: int) -> np.ndarray:
    """The first ``count`` points of the scrambled Sobol sequence seeded with ``seed``: (count, dim) in [0, 1).

    The points of ``scipy.stats.qmc.Sobol(dim, scramble=True, seed=np.random.default_rng(seed))``,
    bit for bit (``tests/test_ranges.py``), without importing ``scipy.stats`` (about 0.7 s):
    the direction numbers v_j of the Joe–Kuo table (primitive polynomial and initial numbers per
    dimension, extended by the Bratley–Fox recurrence), a linear matrix scramble (a random lower
    unit-triangular binary matrix per dimension applied to every v_j) and a random digital shift,
    drawn from the generator's first spawned child in scipy's order (shift bits, then matrices).
    Point k is the shift XOR the v_j of the bits set in k's Gray code k ^ (k >> 1), times 2^-30.
    Without scipy's table file, scipy's engine draws the points.
    """
    import math
    from importlib.util import find_spec

    spec = find_spec("scipy")
    folders = list(spec.submodule_search_locations or ()) if spec else []
    table = next((p for p in (Path(f).joinpath(*SOBOL_DIRECTIONS) for f in folders) if p.is_file()), None)
    rng = np.random.default_rng(seed).spawn(1)[0]
    if table is None:
        from scipy.stats import qmc

        engine = qmc.Sobol(dim, scramble=True, seed=np.random.default_rng(seed))
        return engine.random_base2(max(0, math.ceil(math.log2(count))))[:count]
    bits = SOBOL_BITS
    with np.load(table) as numbers:
        poly, initial = numbers["poly"][:dim].astype(np.int64), numbers["vinit"][:dim].astype(np.int64)
    v = np.ones((dim, bits), np.int64)
    for d in range(1, dim):
        degree = int(poly[d]).bit_length() - 1
        v[d, :degree] = initial[d, :degree]
        for j in range(degree, bits):  # v_j = v_{j-s} ^ (2^s v_{j-s}) ^ XOR_k a_k 2^k v_{j-k}
            new = int(v[d, j - degree])
            for k in range(1, degree + 1):
                if (int(poly[d]) >> (degree - k)) & 1:
                    new ^= int(v[d, j - k]) << k
            v[d, j] = new
    v <<= np.arange(bits - 1, -1, -1)  # column j has its leading bit at 2^(bits-1-j)
    shift = rng.integers(2, size=(dim, bits), dtype=np.uint32).astype(np.int64) @ (1 << np.arange(bits))
    lower = np.tril(rng.integers(2, size=(dim, bits, bits), dtype=np.uint32).astype(np.int64))
    lower[:, np.arange(bits), np.arange(bits)] = 1
    # scrambled v: bit (bits-1-p) is the parity of row p of the matrix (its column i weighing
    # 2^(bits-1-i)) and v; as bit vectors, most significant first: new = L · old (mod 2)
    weights = 1 << np.arange(bits - 1, -1, -1)
    old = (v[:, :, None] & weights) != 0  # (dim, bits j, bits i)
    v = ((np.einsum("dpi,dji->djp", lower, old.astype(np.int64)) & 1) @ weights).astype(np.int64)
    index = np.arange(count, dtype=np.int64)
    gray = index ^ (index >> 1)
    quasi = np.broadcast_to(shift, (count, dim)).copy()
    for j in range(int(count).bit_length()):
        quasi[(gray >> j) & 1 == 1] ^= v[:, j]
    return quasi * (1.0 / 2**bits)
