"""Small dense helpers shared by the preparation, the integration and the active-set steps.

Row-wise products with a shared (2-D) or stacked (3-D) matrix, the projection residual, the
Cholesky factor with its own checks, and the pseudo-inverse of a symmetric PSD block.
"""

from __future__ import annotations

import numpy as np


def _cholesky(B: np.ndarray) -> np.ndarray:
    scale = np.max(np.abs(B), axis=(-2, -1), keepdims=True)
    if not np.all(np.abs(B - np.swapaxes(B, -1, -2)) <= 1e-9 * np.maximum(scale, 1e-300)):
        raise ValueError("B is not symmetric")
    Bs = 0.5 * (B + np.swapaxes(B, -1, -2))
    try:
        return np.linalg.cholesky(Bs)
    except np.linalg.LinAlgError:
        if Bs.ndim == 3:
            for k in range(Bs.shape[0]):
                try:
                    np.linalg.cholesky(Bs[k])
                except np.linalg.LinAlgError:
                    raise ValueError(
                        f"B is not positive definite (Cholesky failed for batch item {k})"
                    ) from None
        raise ValueError("B is not positive definite (Cholesky failed)") from None


def _rowmat(X: np.ndarray, M: np.ndarray) -> np.ndarray:
    """Row-wise product ``X[k] @ M`` (M shared, 2-D) or ``X[k] @ M[k]`` (M stacked, 3-D)."""
    if M.ndim == 2:
        return X @ M
    return np.matmul(X[:, None, :], M)[:, 0, :]


def _residual(Y: np.ndarray, F: np.ndarray, ls: np.ndarray, hs: np.ndarray) -> np.ndarray:
    """Projection residual ``e = F - P_[ls, hs](F - Y)`` (row-wise)."""
    T = F - Y
    np.maximum(T, ls, out=T)
    np.minimum(T, hs, out=T)
    np.subtract(F, T, out=T)
    return T


def _take(keep: np.ndarray, *arrays):
    """``a[keep]`` for each array (None stays None)."""
    return tuple(None if a is None else a[keep] for a in arrays)


def _sumsq(X: np.ndarray) -> np.ndarray:
    return np.einsum("ij,ij->i", X, X)


def _pinv_sym(M: np.ndarray, rcond: float) -> tuple[np.ndarray, np.ndarray | None]:
    """Pseudo-inverse of a symmetric PSD matrix and the projector on its null space (or None)."""
    w, V = np.linalg.eigh(M)
    keep = w > rcond * max(float(w[-1]), 1.0)
    Vk = V[:, keep]
    P = (Vk / w[keep]) @ Vk.T
    if keep.all():
        return P, None
    Vn = V[:, ~keep]
    return P, Vn @ Vn.T
