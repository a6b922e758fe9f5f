"""Putative matches: mutual nearest neighbours that pass Lowe's ratio test.

Both directions come from one distance matrix computed with a BLAS matrix
product (NumPy's ``@``), in row blocks so that memory stays bounded:

* float descriptors (SIFT): squared L2 ``|a|^2 + |b|^2 - 2 a.b``;
* binary descriptors (ORB): bits unpacked to +-1 floats, whose squared L2
  distance is exactly 4 x the Hamming distance (float32 is exact here).

Why not ``cv2.BFMatcher.knnMatch`` or FLANN: the mutual check needs both
directions, which ``knnMatch`` computes twice (and returns as Python
objects), while one BLAS product gives both exactly. FLANN's LSH is faster
for ORB but approximate and randomised (its hash tables come from a
process-wide random state: the same pair matched twice in one process gives
different matches). Timings: ``docs/tuning.md#matcher-sift-orb``.
"""

from __future__ import annotations

import numpy as np

_BLOCK_ROWS = 2048


def binary_to_signs(desc: np.ndarray) -> np.ndarray:
    """Packed binary descriptors (N, B) uint8 to (N, 8B) float32 of +-1."""
    bits = np.unpackbits(np.ascontiguousarray(desc, dtype=np.uint8), axis=1)
    return bits.astype(np.float32) * 2.0 - 1.0


def mutual_ratio_match(
    desc_a: np.ndarray,
    desc_b: np.ndarray,
    ratio: float,
    binary: bool,
    block_rows: int = _BLOCK_ROWS,
) -> np.ndarray:
    """(K, 2) int64 index pairs ``(i in a, j in b)``: mutual nearest neighbours whose
    best distance is below ``ratio`` x the second best (in ``b``, for each ``i``).

    ``binary`` selects the Hamming distance (packed uint8 descriptors) instead
    of L2 (float descriptors). A descriptor of ``b`` claimed by several rows of
    ``a`` at the same distance (ties) is ambiguous and dropped. With a single
    descriptor in ``b`` the ratio test cannot be applied and nothing matches.
    Pairs are sorted by increasing distance ratio (most distinctive first).
    """
    na, nb = len(desc_a), len(desc_b)
    if na == 0 or nb < 2:
        return np.zeros((0, 2), dtype=np.int64)
    if binary:
        a = binary_to_signs(desc_a)
        b = binary_to_signs(desc_b)
        ratio_d = float(ratio)  # squared L2 = 4 Hamming: the ratio acts linearly
    else:
        a = np.ascontiguousarray(desc_a, dtype=np.float32)
        b = np.ascontiguousarray(desc_b, dtype=np.float32)
        ratio_d = float(ratio) ** 2  # on squared distances
    norm_a = np.einsum("ij,ij->i", a, a)
    norm_b = np.einsum("ij,ij->i", b, b)
    bt_neg2 = np.ascontiguousarray(-2.0 * b.T)

    best_j = np.empty(na, dtype=np.int64)
    best_d = np.empty(na, dtype=np.float32)
    second_d = np.empty(na, dtype=np.float32)
    col_min = np.full(nb, np.inf, dtype=np.float32)
    for s in range(0, na, block_rows):
        e = min(na, s + block_rows)
        d = a[s:e] @ bt_neg2
        d += norm_a[s:e, None]
        d += norm_b[None, :]
        rows = np.arange(e - s)
        j = np.argmin(d, axis=1)
        best_j[s:e] = j
        best_d[s:e] = d[rows, j]
        np.minimum(col_min, d.min(axis=0), out=col_min)
        d[rows, j] = np.inf
        second_d[s:e] = d.min(axis=1)

    best_d = np.maximum(best_d, 0.0)
    second_d = np.maximum(second_d, 0.0)
    ok = (best_d < ratio_d * second_d) & (best_d <= col_min[best_j])
    i = np.flatnonzero(ok)
    j = best_j[i]
    # A column reached by two rows at the same (minimal) distance is ambiguous.
    claims = np.bincount(j, minlength=nb)
    unique = claims[j] == 1
    i, j = i[unique], j[unique]
    # Most distinctive first (lowest distance ratio): PROSAC-style samplers use the order.
    order = np.argsort(best_d[i] / np.maximum(second_d[i], 1e-12), kind="stable")
    return np.column_stack([i[order], j[order]]).astype(np.int64)
