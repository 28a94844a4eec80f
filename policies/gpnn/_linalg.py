"""Small dense helpers shared by the preparation, the integration and the active-set steps.

Row-wise products with a shared (2-D) or stacked (3-D) matrix, the projection residual, the
Cholesky factor with its own checks, and the pseudo-inverse of a symmetric PSD block.
"""

from __future__ import annotations

import numpy as np

_EINSUM_MIN = 64  # stacked factored products: einsum from this many problems on, else matmul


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


def _product(M: np.ndarray) -> tuple:
    """Row-wise product ``X -> X @ M`` (``M`` (in, out) or stacked (b, in, out)) prepared for
    :func:`_prod`: a gemm when shared; when stacked the einsum layout whose innermost loop runs
    over the longer of the two axes (C-contiguous), which is several times faster for the thin
    ``nu x mc`` factors than matmul or the other layout."""
    if M.ndim == 2:
        return np.ascontiguousarray(M), 0
    if M.shape[-2] >= M.shape[-1]:  # contract along the contiguous last axis
        return np.ascontiguousarray(np.swapaxes(M, -1, -2)), 1
    return np.ascontiguousarray(M), 2


def _prod(X: np.ndarray, P: tuple) -> np.ndarray:
    """Row-wise ``X[k] @ M`` (or ``X[k] @ M[k]``) for ``P = _product(M)``; ``X`` may have one
    row (broadcast)."""
    M, mode = P
    if mode == 0:
        return X @ M
    if M.shape[0] < _EINSUM_MIN:  # few problems: matmul has less call overhead
        if mode == 1:
            return np.matmul(M, X[:, :, None])[:, :, 0]
        return np.matmul(X[:, None, :], M)[:, 0, :]
    if mode == 1:
        return np.einsum("nji,ni->nj", M, X)
    return np.einsum("ni,nij->nj", X, M)


def _take_product(P: tuple, idx: np.ndarray) -> tuple:
    return P if P[1] == 0 else (P[0][idx], P[1])


def _absmax_rows(E: np.ndarray) -> np.ndarray:
    """``np.abs(E).max(axis=1)`` (0 for no columns); for many rows one column at a time,
    which is several times faster than numpy's reduction along a short axis (same values)."""
    n, m = E.shape
    if n < 256 or m < 2:
        return np.abs(E).max(axis=1, initial=0.0)
    A = np.abs(E)
    out = A[:, 0].copy()
    for j in range(1, m):
        np.maximum(out, A[:, j], out=out)
    return out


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
