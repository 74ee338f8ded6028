"""Matrix products sized to stay on the calling thread.

OpenBLAS splits a product over its threads above ~256 k multiply-adds (matrix x matrix) or ~9 k
elements (matrix x vector). On the harvester both cores are busy (the models run beside the
geometry), so a split product waits for a core: a 40 x 4 x 7000 product measured 16 ms instead of
0.07 ms with one core loaded. Geometry's products are small; cut into pieces under those sizes they
never leave the thread, and nothing else changes (each output element is the same dot product).
"""

from __future__ import annotations

import numpy as np

GEMM_MACS = 200_000  # under OpenBLAS's 65536 * GEMM_MULTITHREAD_THRESHOLD (4)
GEMV_ELEMENTS = 8_000  # under 2304 * GEMM_MULTITHREAD_THRESHOLD


def matmul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a @ b for 2D a, b, computed in row blocks of a that OpenBLAS runs on one thread."""
    m, k = a.shape
    n = b.shape[1] if b.ndim == 2 else 1
    rows = max(GEMM_MACS // max(k * n, 1), 1) if b.ndim == 2 else max(GEMV_ELEMENTS // max(k, 1), 1)
    if m <= rows:
        return a @ b
    out = np.empty((m, n) if b.ndim == 2 else (m,), np.result_type(a, b))
    for i in range(0, m, rows):
        np.matmul(a[i:i + rows], b, out=out[i:i + rows])
    return out


def matmul_cols(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a @ b for 2D a, b, in column blocks of b (when a has few rows and b many columns)."""
    m, k = a.shape
    n = b.shape[1]
    cols = max(GEMM_MACS // max(m * k, 1), 1)
    if n <= cols:
        return a @ b
    out = np.empty((m, n), np.result_type(a, b))
    for j in range(0, n, cols):
        np.matmul(a, b[:, j:j + cols], out=out[:, j:j + cols])
    return out


def vecmat(w: np.ndarray, a: np.ndarray) -> np.ndarray:
    """w @ a for a vector w and a 2D a, summed over row blocks of a."""
    rows = max(GEMV_ELEMENTS // max(a.shape[1], 1), 1)
    if len(a) <= rows:
        return w @ a
    out = w[:rows] @ a[:rows]
    for i in range(rows, len(a), rows):
        out = out + w[i:i + rows] @ a[i:i + rows]
    return out


def gram(q: np.ndarray) -> np.ndarray:
    """q @ q.T for a short, wide q (2 x n pixel coordinates), summed over column blocks."""
    cols = max(GEMM_MACS // max(q.shape[0] * q.shape[0], 1), 1)
    n = q.shape[1]
    if n <= cols:
        return q @ q.T
    out = q[:, :cols] @ q[:, :cols].T
    for j in range(cols, n, cols):
        out = out + q[:, j:j + cols] @ q[:, j:j + cols].T
    return out


def weighted_scatter(points: np.ndarray, w: np.ndarray) -> np.ndarray:
    """sum_i w_i p_i p_i^T for points (N, 3), summed over row blocks."""
    rows = max(GEMM_MACS // 9, 1)
    out = np.zeros((3, 3))
    for i in range(0, len(points), rows):
        p = points[i:i + rows]
        out += (p * w[i:i + rows, None]).T @ p
    return out
