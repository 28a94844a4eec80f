"""Benchmark the batched GPNN QP solver against DAQP, quadprog and (if installed) OSQP.

Problems are MPC-shaped: a 2-D double integrator in error coordinates (T = 0.1 s), control
horizon N (inputs after N held), prediction horizon M, input box and error-state bounds on the M
predicted steps, so ``nu = 2N`` and ``mc = 2N + 4M``. All problems of one shape share ``B`` and
``A`` (as the agents of one space do); ``c, l, h`` follow from the initial error state.

* cold: each QP solved from scratch (GPNN from ``y = 0``, DAQP/quadprog/OSQP without hints);
* warm: like consecutive MPC steps -- each QP's predecessor (same structure, initial state
  propagated with the predecessor's first input plus noise) is solved first (untimed) and its
  solution warm starts the timed solve (GPNN ``y0``, DAQP active set, OSQP primal/dual).

Times are medians per QP in microseconds: one solver call per QP in a Python loop, or for GPNN
one batched call over ``b`` QPs divided by ``b``. ``vs daqp`` is DAQP's median time divided by
the method's (> 1: faster than DAQP), DAQP measured in the same run and mode.

``--qp-file f.npz`` replaces the synthetic problems by recorded ones: arrays ``B`` (nu, nu) or
(n, nu, nu), ``c`` (n, nu), ``A`` (mc, nu) or (n, mc, nu), ``l``, ``h`` (n, mc), in time order;
the warm start of record ``i`` is the solution of record ``i - warm_stride``.

BLAS runs single-threaded unless ``OPENBLAS_NUM_THREADS`` is set.

Example::

    python benchmarks/bench_gpnn.py --shapes 1x5 3x8 5x10 --batches 1 8 64 512
"""

from __future__ import annotations

import os

# Small stacked products are slower with threaded BLAS (and erratic on a shared machine); the
# reference solvers are single-threaded too. Override by setting the variable before running.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")

import argparse  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from dataclasses import dataclass
from pathlib import Path

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from policies.gpnn import GPNNSolver  # noqa: E402
from policies.qp_samples import mpc_data, mpc_structure

try:
    import daqp
except ImportError:  # pragma: no cover - the benchmark needs daqp as reference
    daqp = None
try:
    import quadprog
except ImportError:  # pragma: no cover
    quadprog = None
try:
    import osqp
    import scipy.sparse as sp
except ImportError:  # pragma: no cover
    osqp = None


# --------------------------------------------------------------------------------------------
# problem sets
# --------------------------------------------------------------------------------------------


@dataclass
class QPSet:
    """Target QPs (timed) and their predecessors (warm-start sources), shared or stacked B, A."""

    name: str
    B: np.ndarray  # (nu, nu) or (n, nu, nu)
    A: np.ndarray  # (mc, nu) or (n, mc, nu)
    c: np.ndarray  # (n, nu)
    l: np.ndarray  # (n, mc)
    h: np.ndarray  # (n, mc)
    c0: np.ndarray  # predecessors, same shapes
    l0: np.ndarray
    h0: np.ndarray

    @property
    def n(self) -> int:
        return self.c.shape[0]

    @property
    def shared(self) -> bool:
        return self.B.ndim == 2 and self.A.ndim == 2

    def BA(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        B = self.B if self.B.ndim == 2 else self.B[i]
        A = self.A if self.A.ndim == 2 else self.A[i]
        return B, A


def _daqp_solve(B, c, A, l, h, sense=None):
    if sense is None:
        sense = np.zeros(A.shape[0], dtype=np.int32)
    x, _, flag, info = daqp.solve(B, c, A, h, l, sense)
    return x, flag, info


def synthetic_set(N: int, M: int, n: int, rng, x_scale: float, noise: float) -> QPSet:
    """``n`` feasible consecutive-step pairs of one random MPC structure."""
    s = mpc_structure(rng, N, M)
    B, A = s["B"], s["A"]
    base, target = [], []
    tries = 0
    while len(target) < n:
        tries += 1
        if tries > 100 * n:
            raise RuntimeError(f"could not generate {n} feasible QPs for N={N}, M={M}")
        x0 = rng.standard_normal(4) * x_scale
        c0, l0, h0 = mpc_data(s, x0)
        u0, flag, _ = _daqp_solve(B, c0, A, l0, h0)
        if flag != 1:
            continue
        x1 = x0 @ s["hd"].T + u0[:2] @ s["pd"].T + noise * rng.standard_normal(4)
        c1, l1, h1 = mpc_data(s, x1)
        if _daqp_solve(B, c1, A, l1, h1)[1] != 1:
            continue
        base.append((c0, l0, h0))
        target.append((c1, l1, h1))
    b = [np.array(v) for v in zip(*base, strict=True)]
    t = [np.array(v) for v in zip(*target, strict=True)]
    return QPSet(f"N={N} M={M} (nu={2 * N}, mc={A.shape[0]})", B, A, *t, *b)


def file_set(path: str, stride: int) -> QPSet:
    data = np.load(path)
    B, c, A, l, h = (np.asarray(data[k], dtype=float) for k in ("B", "c", "A", "l", "h"))
    if B.ndim == 3 and np.all(B == B[:1]):
        B = B[0]
    if A.ndim == 3 and np.all(A == A[:1]):
        A = A[0]
    n = c.shape[0]
    if n <= stride:
        raise ValueError(f"{path}: need more than warm_stride = {stride} records, got {n}")
    sl, sl0 = slice(stride, n), slice(0, n - stride)
    B = B if B.ndim == 2 else B[sl]  # structure of the targets
    A = A if A.ndim == 2 else A[sl]
    name = f"{Path(path).name} (nu={c.shape[1]}, mc={l.shape[1]}, n={n - stride})"
    return QPSet(name, B, A, c[sl], l[sl], h[sl], c[sl0], l[sl0], h[sl0])


# --------------------------------------------------------------------------------------------
# timing
# --------------------------------------------------------------------------------------------


def _loop_times(fn, n: int, repeats: int) -> float:
    """Median time of ``fn(i)`` over ``i < n``, ``repeats`` passes."""
    ts = np.empty((repeats, n))
    for r in range(repeats):
        for i in range(n):
            t0 = time.perf_counter()
            fn(i)
            ts[r, i] = time.perf_counter() - t0
    return float(np.median(ts))


def time_daqp(qs: QPSet, senses: np.ndarray, repeats: int) -> float:
    def run(i):
        B, A = qs.BA(i)
        daqp.solve(B, qs.c[i], A, qs.h[i], qs.l[i], senses[i].copy())

    return _loop_times(run, qs.n, repeats)


def time_quadprog(qs: QPSet, repeats: int) -> float:
    mats = []
    for i in range(qs.n):
        _, A = qs.BA(i)
        eq = qs.l[i] == qs.h[i]
        fl, fh = np.isfinite(qs.l[i]) & ~eq, np.isfinite(qs.h[i]) & ~eq
        C = np.vstack([A[eq], A[fl], -A[fh]]).T.copy()
        b = np.concatenate([qs.l[i][eq], qs.l[i][fl], -qs.h[i][fh]])
        mats.append((C, b, int(eq.sum())))

    def run(i):
        B, _ = qs.BA(i)
        C, b, meq = mats[i]
        quadprog.solve_qp(B, -qs.c[i], C, b, meq)

    return _loop_times(run, qs.n, repeats)


def time_osqp(qs: QPSet, warm: bool, repeats: int) -> float:
    prob = osqp.OSQP()
    prob.setup(
        sp.csc_matrix(np.triu(qs.B)), qs.c[0], sp.csc_matrix(qs.A), qs.l[0], qs.h[0],
        verbose=False, eps_abs=1e-8, eps_rel=1e-8, polish=False, warm_starting=warm,
    )
    starts = []
    if warm:
        for i in range(qs.n):
            prob.update(q=qs.c0[i], l=qs.l0[i], u=qs.h0[i])
            r = prob.solve()
            starts.append((r.x.copy(), r.y.copy()))

    def run(i):
        prob.update(q=qs.c[i], l=qs.l[i], u=qs.h[i])
        if warm:
            prob.warm_start(x=starts[i][0], y=starts[i][1])
        prob.solve()

    return _loop_times(run, qs.n, repeats)


class GPNNRunner:
    """Solves slices of a QP set with GPNN (prepared once when ``B``, ``A`` are shared)."""

    def __init__(self, qs: QPSet, tol: float) -> None:
        self.qs = qs
        self.solver = GPNNSolver(tol=tol)
        self.prepared = self.solver.prepare(qs.B, qs.A) if qs.shared else None
        self.y_warm = self(slice(0, qs.n), None, base=True).y

    def __call__(self, sl, y0, base: bool = False):
        qs = self.qs
        c, l, h = (qs.c0, qs.l0, qs.h0) if base else (qs.c, qs.l, qs.h)
        if self.prepared is not None:
            return self.prepared.solve(c[sl], l[sl], h[sl], y0)
        B = qs.B if qs.B.ndim == 2 else qs.B[sl]
        A = qs.A if qs.A.ndim == 2 else qs.A[sl]
        return self.solver.solve(B, c[sl], A, l[sl], h[sl], y0)

    def loop_time(self, warm: bool, repeats: int) -> float:
        yw = self.y_warm
        return _loop_times(lambda i: self(i, yw[i] if warm else None), self.qs.n, repeats)

    def batch_time(self, b: int, warm: bool, repeats: int) -> float:
        ts = []
        for _ in range(max(repeats, 5)):
            for k in range(0, self.qs.n - b + 1, b):
                sl = slice(k, k + b)
                y0 = self.y_warm[sl] if warm else None
                t0 = time.perf_counter()
                self(sl, y0)
                ts.append((time.perf_counter() - t0) / b)
        return float(np.median(ts))


def bench_set(qs: QPSet, batches, repeats: int, tol: float, use_osqp: bool, rows: list):
    n = qs.n
    # references and warm-start data (untimed)
    u_ref = np.empty_like(qs.c)
    sense_cold = np.zeros((n, qs.l.shape[1]), dtype=np.int32)
    sense_warm = np.zeros_like(sense_cold)
    for i in range(n):
        B, A = qs.BA(i)
        u_ref[i], flag, _ = _daqp_solve(B, qs.c[i], A, qs.l[i], qs.h[i])
        lam = _daqp_solve(B, qs.c0[i], A, qs.l0[i], qs.h0[i])[2]["lam"]
        sense_warm[i, lam > 0] = 1  # upper bound active
        sense_warm[i, lam < 0] = 3  # lower bound active (ACTIVE | LOWER)
    gp = GPNNRunner(qs, tol)

    for mode in ("cold", "warm"):
        warm = mode == "warm"
        t_daqp = time_daqp(qs, sense_warm if warm else sense_cold, repeats)
        rows.append((qs.name, mode, "daqp", "loop", t_daqp, 1.0, "", ""))
        if quadprog is not None and not warm:
            t = time_quadprog(qs, repeats)
            rows.append((qs.name, mode, "quadprog", "loop", t, t_daqp / t, "", ""))
        if use_osqp and osqp is not None and qs.shared:
            t = time_osqp(qs, warm, repeats)
            rows.append((qs.name, mode, "osqp", "loop", t, t_daqp / t, "", ""))

        t = gp.loop_time(warm, repeats)
        res = gp(slice(0, n), gp.y_warm if warm else None)
        err = np.abs(res.u - u_ref).max()
        its = res.iterations
        its_s = f"{np.median(its):.0f}/{np.percentile(its, 90):.0f}/{its.max()}"
        ok = f"{err:.1e} {int(np.count_nonzero(res.solved))}/{n}"
        rows.append((qs.name, mode, "gpnn", "loop", t, t_daqp / t, its_s, ok))
        for b in batches:
            if b <= n:
                t = gp.batch_time(b, warm, repeats)
                rows.append((qs.name, mode, "gpnn", f"batch {b}", t, t_daqp / t, "", ""))


def print_table(rows: list) -> None:
    head = ("problem set", "mode", "method", "calls", "us/QP", "vs daqp", "iters p50/p90/max",
            "max|u-u_daqp| solved")
    body = [
        (r[0], r[1], r[2], r[3], f"{r[4] * 1e6:.1f}", f"{r[5]:.2f}x", r[6], r[7]) for r in rows
    ]
    widths = [max(len(str(x[k])) for x in [head, *body]) for k in range(len(head))]
    line = "  ".join(f"{{:<{w}}}" for w in widths)
    print(line.format(*head))
    print("  ".join("-" * w for w in widths))
    for r in body:
        print(line.format(*r))


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--shapes", nargs="+", default=["1x5", "3x8", "5x10"],
                    help="MPC shapes NxM (control horizon x prediction horizon)")
    ap.add_argument("--n-qps", type=int, default=512, help="QPs per shape")
    ap.add_argument("--batches", type=int, nargs="+", default=[1, 8, 64, 512])
    ap.add_argument("--repeats", type=int, default=3, help="timing repetitions")
    ap.add_argument("--tol", type=float, default=1e-9, help="GPNN tolerance")
    ap.add_argument("--x-scale", type=float, default=0.5, help="std of the initial error state")
    ap.add_argument("--noise", type=float, default=0.01, help="state noise between steps")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--qp-file", help="npz with B, c, A, l, h (leading batch axis)")
    ap.add_argument("--warm-stride", type=int, default=1,
                    help="warm start record i from record i - stride (--qp-file)")
    ap.add_argument("--no-osqp", action="store_true", help="skip OSQP even if installed")
    args = ap.parse_args(argv)
    if daqp is None:
        raise SystemExit("the benchmark needs daqp (pip install daqp)")

    rng = np.random.default_rng(args.seed)
    if args.qp_file:
        sets = [file_set(args.qp_file, args.warm_stride)]
    else:
        sets = []
        for shape in args.shapes:
            N, M = (int(v) for v in shape.lower().split("x"))
            sets.append(synthetic_set(N, M, args.n_qps, rng, args.x_scale, args.noise))
    rows: list = []
    for qs in sets:
        bench_set(qs, args.batches, args.repeats, args.tol, not args.no_osqp, rows)
    print_table(rows)


if __name__ == "__main__":
    main()
