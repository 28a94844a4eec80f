"""Benchmark the distributed MPC's QPs (GPNN vs DAQP, quadprog, OSQP) and the whole DMPC step.

The QPs are recorded from closed-loop DMPC runs of Example A and Example B on the ideal backend
(``DistributedMPC(record_qps=True)``: 2 QPs per agent and step, ``nu = 2N``, ``mc = 2N + 4M``;
``B`` differs between spaces and with the rounded path tangent, ``A`` is shared).

Three tables:

1. **Per QP, one shared B** (``benchmarks/bench_gpnn.py``'s ``bench_set`` and table): the
   largest group of recorded QPs that share one ``B`` (one agent's space at one rounded
   tangent), one QP at a time and batched (batches count QPs). Warm = the same agent's and
   space's solution one control step earlier.
2. **Per QP, batched over envs**: ``b`` envs (b in ``--envs``) each contribute one control step
   (2n QPs; the envs replicate recorded steps, each env a different one). ``gpnn``: the
   ``2n b`` QPs in one call with stacked ``B`` (as :class:`DistributedMPC` does for one env;
   prepared outside the timing, since ``B`` only changes when a tangent crosses its rounding
   grid); ``gpnn grouped``: one shared-``B`` call per distinct ``B`` (typically 2n to 3 x 2n
   calls whatever ``b``); DAQP / quadprog / OSQP one QP at a time (OSQP: one workspace per
   distinct ``B``, updated with ``q, l, u``; warm-started from the previous step's primal-dual
   pair; quadprog cold only). Accuracy is matched: GPNN ``tol`` 1e-9, DAQP ``primal_tol``
   1e-10, OSQP ``eps`` 1e-8 (the largest ``|u - u_daqp|`` is reported).
3. **The whole DMPC step** (``act_array``: 2n QP builds, the batched solve, messages) on
   Example A, closed loop, median and 90th percentile, GPNN and DAQP.

Times are medians in microseconds; ``vs daqp`` is DAQP's time divided by the method's, both
measured in the same run and mode. BLAS is single-threaded unless ``OPENBLAS_NUM_THREADS`` is
set.

Example::

    python benchmarks/bench_dmpc.py                   # everything, ~1 min
    python benchmarks/bench_dmpc.py --envs 1 8 --skip-sets --save-qps /tmp/qps
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")

import argparse  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
import warnings  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_gpnn import QPSet, bench_set, daqp, osqp, print_table, quadprog  # noqa: E402

from nmm_envs.envs.coop_transport import CoopTransportEnv  # noqa: E402
from policies.dmpc import DistributedMPC  # noqa: E402
from policies.gpnn import GPNNSolver  # noqa: E402

if osqp is not None:
    import scipy.sparse as sp


# --------------------------------------------------------------------------------------------
# recording
# --------------------------------------------------------------------------------------------


def record(scenario: str, backend: str = "ideal", steps: int | None = None, **kw):
    """Closed-loop DMPC run; returns (recorded QPs dict, 2n, step times in s)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        env = CoopTransportEnv(scenario, backend=backend)
        obs, _ = env.reset(seed=0)
    pol = DistributedMPC.from_env(env, record_qps=True, **kw)
    times = []
    k = 0
    while env.agents and (steps is None or k < steps):
        act = pol.act(obs)
        times.append(pol.last_info["step_time"])
        obs, *_ = env.step(act)
        k += 1
    env.close()
    return pol.recorded_qps(), 2 * pol.scenario.n_robots, np.array(times)


def shared_b_set(q: dict, per_step: int, name: str) -> QPSet:
    """The largest group of recorded QPs sharing one ``B``, as a bench_gpnn set (warm start:
    the same agent's and space's QP one step earlier)."""
    B, A = q["B"], q["A"]
    sl = slice(per_step, None)
    keys = np.array([b.tobytes() for b in B[sl]])
    uniq, counts = np.unique(keys, return_counts=True)
    idx = np.flatnonzero(keys == uniq[np.argmax(counts)])
    tgt, pre = idx + per_step, idx
    return QPSet(f"{name} one B (n={idx.size})", B[tgt[0]], A, q["c"][tgt], q["l"][tgt],
                 q["h"][tgt], q["c"][pre], q["l"][pre], q["h"][pre])


# --------------------------------------------------------------------------------------------
# batched over envs
# --------------------------------------------------------------------------------------------


def _daqp(B, c, A, l, h, sense):
    x, _, flag, info = daqp.solve(B, c, A, h, l, sense, primal_tol=1e-10)
    return np.asarray(x), flag, np.asarray(info["lam"])


def env_batches(q, per_step, n_envs, passes, rng):
    """Index arrays (passes, n_envs * per_step) of target QPs; predecessors are ``- per_step``."""
    steps = len(q["c"]) // per_step
    out = []
    for _ in range(passes):
        s = rng.choice(np.arange(1, steps), size=n_envs, replace=n_envs > steps - 1)
        out.append((s[:, None] * per_step + np.arange(per_step)[None]).ravel())
    return out


def bench_envs(q, per_step, name, envs, passes, use_osqp, rng, rows):
    A = q["A"]
    mc = A.shape[0]
    solver = GPNNSolver(tol=1e-9)
    for b in envs:
        groups = env_batches(q, per_step, b, passes, rng)
        nq = groups[0].size
        methods = ("daqp", "quadprog", "osqp", "gpnn", "gpnn grouped")
        res = {m: {"cold": [], "warm": []} for m in methods}
        err = {m: 0.0 for m in res}
        iters, n_groups = [], []
        for idx in groups:
            pre = idx - per_step
            B = q["B"][idx]
            c, l, h = q["c"][idx], q["l"][idx], q["h"][idx]
            # references and warm-start data (untimed)
            ref = np.empty((nq, B.shape[1]))
            sense_w = np.zeros((nq, mc), dtype=np.int32)
            for k in range(nq):
                ref[k] = _daqp(B[k], c[k], A, l[k], h[k], np.zeros(mc, np.int32))[0]
                lam = _daqp(B[k], q["c"][pre[k]], A, q["l"][pre[k]], q["h"][pre[k]],
                            np.zeros(mc, np.int32))[2]
                sense_w[k, lam > 0] = 1
                sense_w[k, lam < 0] = 3
            prep = solver.prepare(B, A)
            y_prev = prep.solve(q["c"][pre], q["l"][pre], q["h"][pre]).y
            # grouped: one shared-B call per distinct B (all prepared once, like ``prep``)
            keys = [b_.tobytes() for b_ in B]
            groups_b: dict[bytes, list] = {}
            for k, key in enumerate(keys):
                groups_b.setdefault(key, []).append(k)
            grouped = [(np.array(g), solver.prepare(B[g[0]], A)) for g in groups_b.values()]
            n_groups.append(len(grouped))
            for mode in ("cold", "warm"):
                y0 = None if mode == "cold" else y_prev
                t0 = time.perf_counter()
                r = prep.solve(c, l, h, y0, check=False)  # as the policy calls it
                res["gpnn"][mode].append((time.perf_counter() - t0) / nq)
                err["gpnn"] = max(err["gpnn"], float(np.abs(r.u - ref).max()))
                if mode == "warm":
                    iters.extend(r.iterations.tolist())
                u_g = np.empty_like(ref)
                t0 = time.perf_counter()
                for g, pg in grouped:
                    u_g[g] = pg.solve(c[g], l[g], h[g], None if y0 is None else y0[g]).u
                res["gpnn grouped"][mode].append((time.perf_counter() - t0) / nq)
                err["gpnn grouped"] = max(err["gpnn grouped"], float(np.abs(u_g - ref).max()))
                sense = np.zeros((nq, mc), np.int32) if mode == "cold" else sense_w
                t0 = time.perf_counter()
                for k in range(nq):
                    daqp.solve(B[k], c[k], A, h[k], l[k], sense[k].copy(), primal_tol=1e-10)
                res["daqp"][mode].append((time.perf_counter() - t0) / nq)
            if quadprog is not None:
                C = np.vstack([A, -A]).T.copy()
                t0 = time.perf_counter()
                for k in range(nq):
                    quadprog.solve_qp(B[k], -c[k], C, np.concatenate([l[k], -h[k]]), 0)
                res["quadprog"]["cold"].append((time.perf_counter() - t0) / nq)
            if use_osqp and osqp is not None:
                for mode in ("cold", "warm"):
                    t, e = _osqp_loop(q, idx, pre, ref, warm=mode == "warm")
                    res["osqp"][mode].append(t / nq)
                    err["osqp"] = max(err["osqp"], e)
        label = f"{name}: {b} env(s) x {per_step} QPs"
        for mode in ("cold", "warm"):
            t_d = float(np.median(res["daqp"][mode]))
            for m in methods:
                if not res[m][mode]:
                    continue
                t = float(np.median(res[m][mode]))
                calls = {"gpnn": "1 call", "gpnn grouped": f"{np.median(n_groups):.0f} calls"}
                calls = calls.get(m, f"loop {nq}")
                extra = ""
                if m == "gpnn" and mode == "warm":
                    it = np.array(iters)
                    extra = f"{np.median(it):.0f}/{np.percentile(it, 90):.0f}/{it.max()}"
                acc = f"{err[m]:.1e}" if m != "daqp" and m != "quadprog" else ""
                rows.append((label, mode, m, calls, t, t_d / t, extra, acc))


def _osqp_loop(q, idx, pre, ref, warm: bool):
    """OSQP one QP at a time; one workspace per distinct B (setup untimed)."""
    A = sp.csc_matrix(q["A"])
    work: dict[bytes, object] = {}
    starts = {}
    for k, i in enumerate(idx):
        key = q["B"][i].tobytes()
        if key not in work:
            prob = osqp.OSQP()
            prob.setup(sp.csc_matrix(np.triu(q["B"][i])), q["c"][i], A, q["l"][i], q["h"][i],
                       verbose=False, eps_abs=1e-8, eps_rel=1e-8, polish=False,
                       warm_starting=warm, max_iter=100_000)
            work[key] = prob
        if warm:
            prob = work[key]
            j = pre[k]
            prob.update(q=q["c"][j], l=q["l"][j], u=q["h"][j])
            r = prob.solve()
            starts[k] = (r.x.copy(), r.y.copy())
    err = 0.0
    t0 = time.perf_counter()
    out = []
    for k, i in enumerate(idx):
        prob = work[q["B"][i].tobytes()]
        prob.update(q=q["c"][i], l=q["l"][i], u=q["h"][i])
        if warm:
            prob.warm_start(x=starts[k][0], y=starts[k][1])
        out.append(prob.solve().x)
    t = time.perf_counter() - t0
    err = float(np.abs(np.array(out) - ref).max())
    return t, err


# --------------------------------------------------------------------------------------------
# the whole step
# --------------------------------------------------------------------------------------------


def bench_step(rows_step, repeats: int):
    for solver in ("gpnn", "daqp"):
        ts = []
        for _ in range(repeats):
            _, _, t = record("example_a", solver=solver)
            ts.append(t)
        t = np.concatenate(ts)
        rows_step.append((solver, len(t), np.median(t) * 1e6, np.percentile(t, 90) * 1e6))


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--envs", type=int, nargs="+", default=[1, 8, 64, 512],
                    help="env counts of the batched-over-envs table")
    ap.add_argument("--batches", type=int, nargs="+", default=[6, 48, 384],
                    help="GPNN batch sizes (QPs) of the recorded-set table")
    ap.add_argument("--passes", type=int, default=20, help="env batches timed per size")
    ap.add_argument("--repeats", type=int, default=3, help="timing repetitions")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--no-osqp", action="store_true")
    ap.add_argument("--skip-sets", action="store_true", help="skip the shared-B table")
    ap.add_argument("--skip-step", action="store_true", help="skip the whole-step timing")
    ap.add_argument("--save-qps", help="write the recorded QPs to PREFIX_{a,b}.npz")
    args = ap.parse_args(argv)
    if daqp is None:
        raise SystemExit("the benchmark needs daqp (pip install daqp)")
    rng = np.random.default_rng(args.seed)

    recs = {"example_a": record("example_a"), "example_b": record("example_b")}
    if args.save_qps:
        for name, (q, per_step, _) in recs.items():
            np.savez(f"{args.save_qps}_{name[-1]}.npz", **q, per_step=per_step)

    if not args.skip_sets:
        rows: list = []
        for name, (q, per_step, _) in recs.items():
            qs = shared_b_set(q, per_step, name)
            bench_set(qs, [b for b in args.batches if b <= qs.n], args.repeats, 1e-9,
                      not args.no_osqp, rows)
        print("\n1. Per QP, recorded QPs sharing one B (bench_gpnn.bench_set)\n")
        print_table(rows)

    rows = []
    for name, (q, per_step, _) in recs.items():
        bench_envs(q, per_step, name, args.envs, args.passes, not args.no_osqp, rng, rows)
    print("\n2. Per QP, one control step of b envs (2n QPs each) per call\n")
    print_table(rows)

    if not args.skip_step:
        rows_step: list = []
        bench_step(rows_step, args.repeats)
        print("\n3. Whole DMPC step, Example A (3 agents x 2 spaces), closed loop, ideal backend\n")
        print(f"{'solver':<8}{'steps':>8}{'median us':>12}{'p90 us':>10}")
        for s, n, med, p90 in rows_step:
            print(f"{s:<8}{n:>8}{med:>12.1f}{p90:>10.1f}")


if __name__ == "__main__":
    main()
