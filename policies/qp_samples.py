"""Random MPC-shaped QPs (a 2-D double integrator over M steps with N moves) for the GPNN's
tests and benchmarks: input box plus error-state bounds, ``min 1/2 u'Bu + c'u, l <= Au <= h``.
"""

from __future__ import annotations

import numpy as np

__all__ = ["mpc_structure", "mpc_data"]


def mpc_structure(rng: np.random.Generator, N: int, M: int, T: float = 0.1) -> dict:
    """Random MPC QP structure: ``c = Kc x0``, ``l = lo0 - Kl x0``, ``h = hi0 - Kl x0``."""
    hd = np.block([[np.eye(2), T * np.eye(2)], [np.zeros((2, 2)), np.eye(2)]])
    pd = np.vstack([T * T / 2 * np.eye(2), T * np.eye(2)])
    Phi = np.zeros((4 * M, 4))
    Gam = np.zeros((4 * M, 2 * N))
    x, G = np.eye(4), np.zeros((4, 2 * N))
    for k in range(M):
        j = min(k, N - 1)
        G = hd @ G
        G[:, 2 * j : 2 * j + 2] += pd
        x = hd @ x
        Phi[4 * k : 4 * k + 4] = x
        Gam[4 * k : 4 * k + 4] = G
    qw, rw = rng.uniform(5, 30), rng.uniform(0.05, 0.5)
    Qbar = np.kron(np.eye(M), qw * np.diag([1, 1, rng.uniform(0.05, 1), rng.uniform(0.05, 1)]))
    Qbar[-4:, -4:] *= rng.uniform(1, 5)  # terminal weight
    xmax = np.tile(rng.uniform(0.3, 1.5, 4), M)
    umax = rng.uniform(0.5, 2.0)
    return {
        "B": 2 * (Gam.T @ Qbar @ Gam + rw * np.eye(2 * N)),
        "A": np.vstack([np.eye(2 * N), Gam]),
        "Kc": 2 * Gam.T @ Qbar @ Phi,
        "Kl": np.vstack([np.zeros((2 * N, 4)), Phi]),
        "lo0": np.concatenate([-umax * np.ones(2 * N), -xmax]),
        "hi0": np.concatenate([umax * np.ones(2 * N), xmax]),
        "hd": hd,
        "pd": pd,
    }


def mpc_data(s: dict, x0: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    off = x0 @ s["Kl"].T
    return x0 @ s["Kc"].T, s["lo0"] - off, s["hi0"] - off
