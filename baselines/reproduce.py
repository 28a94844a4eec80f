"""Reproduce the paper's comparison: GPNN-DMPC vs consensus on Example A, DMPC on Example B.

    python -m baselines.reproduce [--backends ideal pybullet] [--out outputs/reproduction]
                                  [--duration SECONDS] [--no-video] [--no-sensitivity]
                                  [--docs docs/figures]

Runs DMPC, the paper's consensus law (``consensus``) and its feedforward variant
(``consensus_ff``, a stronger baseline) on ``ExampleA-v0`` and DMPC on ``ExampleB-v0`` on each
backend, writes the figures that correspond to the paper's (trajectories, Figs. 1, 8; tracking
and velocity errors, Figs. 2-3, 9-10; neighbour errors on the graph, Figs. 4-5, 12-13;
path-parameter synchronisation, Fig. 11; inputs with the +-1 bounds, Fig. 6), an MP4 of the
PyBullet Example B run, a Markdown table of the metrics, the paper's claims (DESIGN.md,
"Reproduction targets") checked one by one as held / not held with the measured figures, and
the sensitivity of the synchronisation claim B3 to the gains the paper omits
(:mod:`baselines.repro_sensitivity`). No controller is tuned to make a claim hold; the claims
about "consensus" are judged on the paper's law. ``--docs DIR`` also copies the figures the
README shows (:data:`README_FIGURES`) into DIR.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import shutil

import numpy as np

from nmm_envs.task.library import SCENARIOS

from . import repro_plots as plots
from .repro_runs import CONTROLLERS, Trace, run_episode
from .repro_sensitivity import sensitivity, sensitivity_table

TOL = 0.01  # m and m/s: "converged" means below 1 cm (1 cm/s)
END_MARGIN = 5.0  # s before the path's end excluded from settling/recovery (see metrics())
SETTLED = (40.0, 50.0)  # s: Example A's settled window before the disturbance (A3's level)
# B4: windows of each robot's own EE path parameter. The baseline's corners at sigma 30 and 40
# are blended over +-3; "before" starts past the obstacles (sigma ~13-20), "after" stops short
# of the path's end at 50 (where the references stop).
SWITCH_WINDOWS = {"before": (20.0, 27.0), "during": (27.0, 43.0), "after": (43.0, 47.0)}
README_FIGURES = (
    "example_a_pybullet_tracking_errors.png",
    "example_a_pybullet_inputs.png",
    "example_b_pybullet_dmpc_trajectories.png",
    "example_b_pybullet_sync_errors.png",
)
"""The reproduction figures the README shows (from ``docs/figures``, copied by ``--docs``)."""
SWITCH_MARGIN = 0.2  # B4 needs the switch's peak EE error 20% above the peaks before and after


# -- metrics -------------------------------------------------------------------------------
def _max_error(tr: Trace) -> np.ndarray:
    """Largest EE/base position error over robots and spaces per step (T,)."""
    return np.maximum(tr.errors("ee")[0].max(axis=1), tr.errors("base")[0].max(axis=1))


def settling_time(tr: Trace, until: float | None = None) -> float:
    """First time after which the largest position error stays below TOL (until ``until``)."""
    err = _max_error(tr)
    window = tr.t < (until if until is not None else np.inf)
    bad = np.nonzero((err >= TOL) & window)[0]
    if len(bad) == 0:
        return 0.0
    last = bad[-1]
    return float(tr.t[last + 1]) if last + 1 < len(tr.t) and window[last + 1] else float("nan")


def recovery_time(tr: Trace, start: float, until: float) -> float:
    """Seconds after ``start`` until every error is back within TOL of its settled level.

    The settled level is each robot's mean EE and base position error over :data:`SETTLED`
    (about zero for a converging controller, the steady lag for the paper's consensus law);
    recovered means the largest deviation from it stays below TOL until ``until`` (NaN: never).
    """
    t = tr.t
    err = np.stack([tr.errors("ee")[0], tr.errors("base")[0]], axis=1)  # (T, 2, n)
    calm = (t >= SETTLED[0]) & (t < SETTLED[1])
    level = err[calm].mean(axis=0) if calm.any() else np.zeros(err.shape[1:])
    dev = np.abs(err - level).max(axis=(1, 2))
    after = (t >= start) & (t < until)
    bad = np.nonzero((dev >= TOL) & after)[0]
    if len(bad) == 0:
        return 0.0
    nxt = bad[-1] + 1
    return float(t[nxt] - start) if nxt < len(t) and after[nxt] else float("nan")


def metrics(tr: Trace, u_max: float) -> dict:
    # where the baseline ends its reference stops (sigma is capped, the reference velocity
    # drops to zero): a ~1 cm blip in the last second that says nothing about convergence.
    # Settling, recovery and the RMS errors are judged up to END_MARGIN seconds before the
    # nominal end.
    end = SCENARIOS[tr.scenario]().duration - END_MARGIN
    late = (tr.t > 15.0) & (tr.t < end)
    if tr.scenario == "example_a":  # the disturbance window and 10 s after it are excluded
        late &= ~((tr.t >= 50.0) & (tr.t < 65.0))
    rms = lambda x: float(np.sqrt(np.mean(np.square(x)))) if x.size else float("nan")  # noqa: E731
    ee_p, ee_v = tr.errors("ee")
    b_p, b_v = tr.errors("base")
    out = {
        "rms_ee_error_after_15s": rms(ee_p[late]),
        "rms_base_error_after_15s": rms(b_p[late]),
        "rms_ee_vel_error_after_15s": rms(ee_v[late]),
        "rms_base_vel_error_after_15s": rms(b_v[late]),
        "settling_time": settling_time(tr, until=50.0 if tr.scenario == "example_a" else end),
        "peak_abs_u": float(np.abs(tr.u_cmd).max()),
        "rms_u": rms(tr.u_applied),
        "time_outside_bounds": float(np.mean(np.any(np.abs(tr.u_cmd) > u_max + 1e-9, axis=(1, 2)))),
        "peak_internal_force": float(tr.internal_force.max()),
        "collision_steps": int(np.sum(tr.base_contact.any(axis=1))),
        "delivered": bool(tr.summary.get("delivered")),
        "max_sync_error_after_10s": float(
            np.abs(tr.sync_errors("ee")[tr.t > 10.0]).max(initial=0.0)
        ),
        "compute_ms_per_step": 1e3 * float(np.mean(tr.compute_time)),
        "duration": float(tr.t[-1]),
    }
    if tr.scenario == "example_a":  # A2: the error's variation once settled (15-50 s)
        calm = (tr.t >= 15.0) & (tr.t < SETTLED[1])
        both = np.concatenate([ee_p[calm], b_p[calm]], axis=1)
        out["settled_error_spread"] = float(np.ptp(both, axis=0).max()) if calm.any() else np.nan
    if tr.scenario == "example_b":  # the path switch, in windows of each robot's own sigma
        for name, (lo, hi) in SWITCH_WINDOWS.items():
            window = (tr.sigma_ee >= lo) & (tr.sigma_ee < hi)  # (T, n)
            out[f"max_ee_error_{name}_switch"] = (
                float(ee_p[window].max()) if window.any() else float("nan")
            )
            out[f"time_{name}_switch"] = (
                [float(tr.t[window.any(axis=1)][0]), float(tr.t[window.any(axis=1)][-1])]
                if window.any()
                else None
            )
    if tr.scenario == "example_a" and tr.t[-1] > 55.0:
        out["recovery_time_after_disturbance"] = recovery_time(tr, 55.0, end)
    return out


# -- claims ---------------------------------------------------------------------------------
def check_claims(results: dict, backend: str) -> list[dict]:
    """The paper's claims (DESIGN.md "Reproduction targets") on one backend's runs.

    A claim whose time window the runs do not cover (``--duration`` shortened them) is
    reported as not evaluated rather than judged.
    """
    claims = []

    def claim(cid, text, runs, needs, held, measured):
        if min(r["duration"] for r in runs) < needs - 0.05:
            held, measured = None, f"not evaluated: needs {needs:.0f} s of simulation"
        claims.append(
            {
                "backend": backend,
                "id": cid,
                "claim": text,
                "held": None if held is None else bool(held),
                "measured": measured,
            }
        )

    d, c, b = (
        results.get((backend, s, ctrl))
        for s, ctrl in (("example_a", "dmpc"), ("example_a", "consensus"), ("example_b", "dmpc"))
    )
    if d and c:
        claim(
            "A1",
            "DMPC tracking and velocity errors converge to zero quickly (below 1 cm within 15 s)",
            [d],
            20.0,
            d["settling_time"] <= 15.0 and d["rms_ee_vel_error_after_15s"] < TOL,
            f"settling {d['settling_time']:.1f} s, RMS EE/base error after 15 s "
            f"{100 * d['rms_ee_error_after_15s']:.2g}/{100 * d['rms_base_error_after_15s']:.2g} cm",
        )
        spread = c.get("settled_error_spread", float("nan"))
        claim(
            "A2",
            "consensus settles at a non-zero error within 15 s (oscillation not judged)",
            [c],
            20.0,
            (c["rms_ee_error_after_15s"] >= TOL or c["rms_base_error_after_15s"] >= TOL)
            and spread < TOL,
            f"consensus RMS EE/base error after 15 s {100 * c['rms_ee_error_after_15s']:.2f}/"
            f"{100 * c['rms_base_error_after_15s']:.2f} cm, varying by {100 * spread:.2f} cm "
            "over 15-50 s",
        )
        rd = d.get("recovery_time_after_disturbance", float("nan"))
        rc = c.get("recovery_time_after_disturbance", float("nan"))
        claim(
            "A3",
            "both recover from the 50-55 s disturbance, consensus slower",
            [d, c],
            70.0,
            np.isfinite(rd) and np.isfinite(rc) and rc > rd,
            f"back within 1 cm of the 40-50 s level after 55 s: DMPC {rd:.1f} s, "
            f"consensus {rc:.1f} s",
        )
        claim(
            "A4",
            "DMPC inputs stay within [-1, 1] and are smaller than the consensus inputs",
            [d, c],
            0.0,
            d["peak_abs_u"] <= 1.0 + 1e-9 and d["rms_u"] < c["rms_u"],
            f"peak |u| DMPC {d['peak_abs_u']:.2f} vs consensus {c['peak_abs_u']:.2f}; RMS u "
            f"{d['rms_u']:.3f} vs {c['rms_u']:.3f} m/s^2",
        )
    if b:
        claim(
            "B1",
            "bases avoid both obstacles and return to their paths",
            [b],
            45.0,
            b["collision_steps"] == 0 and b["rms_base_error_after_15s"] < 5 * TOL,
            f"{b['collision_steps']} contact steps, RMS base error after 15 s "
            f"{100 * b['rms_base_error_after_15s']:.2f} cm",
        )
        claim(
            "B2",
            "EEs keep the rigid structure and the object is delivered",
            [b],
            142.0,
            b["delivered"] and b["rms_ee_error_after_15s"] < 5 * TOL,
            f"delivered {b['delivered']}, RMS EE error after 15 s "
            f"{100 * b['rms_ee_error_after_15s']:.2f} cm",
        )
        claim(
            "B3",
            "path parameters synchronise within about 10 s",
            [b],
            15.0,
            b["max_sync_error_after_10s"] < 0.05,
            f"largest EE |sigma_i - sigma_j| after 10 s: {b['max_sync_error_after_10s']:.3f} "
            "(needs < 0.05; see the gamma/W sensitivity table)",
        )
        before, during, after = (
            b.get(f"max_ee_error_{w}_switch", float("nan")) for w in ("before", "during", "after")
        )
        m = 1.0 + SWITCH_MARGIN
        span = b.get("time_during_switch") or [float("nan")] * 2
        (lb, hb), (ld, hd), (la, ha) = SWITCH_WINDOWS.values()
        claim(
            "B4",
            "EE tracking errors grow during the path switch and recover",
            [b],
            130.0,
            during > m * before and during > m * after,
            f"peak EE error with own sigma in {lb:g}-{hb:g} / {ld:g}-{hd:g} (the switch, "
            f"{span[0]:.0f}-{span[1]:.0f} s; the paper's 85-115 s) / {la:g}-{ha:g}: "
            f"{100 * before:.2f} / {100 * during:.2f} / {100 * after:.2f} cm "
            f"(needs the switch {100 * SWITCH_MARGIN:.0f}% above both)",
        )
    return claims


# -- output ---------------------------------------------------------------------------------
COLUMNS = [
    ("rms_ee_error_after_15s", "RMS EE err >15 s [cm]", 100),
    ("rms_base_error_after_15s", "RMS base err >15 s [cm]", 100),
    ("rms_ee_vel_error_after_15s", "RMS EE vel err [cm/s]", 100),
    ("settling_time", "settling [s]", 1),
    ("peak_abs_u", "peak abs u", 1),
    ("time_outside_bounds", "time outside bounds", 1),
    ("recovery_time_after_disturbance", "recovery [s]", 1),
    ("peak_internal_force", "peak F_int [N]", 1),
    ("collision_steps", "collisions", 1),
    ("delivered", "delivered", 1),
]


def markdown_table(results: dict) -> str:
    head = (
        "| backend | scenario | controller | " + " | ".join(name for _, name, _ in COLUMNS) + " |"
    )
    rows = [head, "|" + " --- |" * (3 + len(COLUMNS))]
    for (backend, scenario, ctrl), m in sorted(results.items()):
        cells = []
        for key, _, scale in COLUMNS:
            v = m.get(key)
            cells.append(
                "-" if v is None else (str(v) if isinstance(v, (bool, int)) else f"{scale * v:.3g}")
            )
        rows.append(f"| {backend} | {scenario} | {ctrl} | " + " | ".join(cells) + " |")
    return "\n".join(rows)


def claims_table(claims: list[dict]) -> str:
    rows = ["| backend | id | claim | held | measured |", "| --- | --- | --- | --- | --- |"]
    verdict = {True: "held", False: "NOT held", None: "n/a"}
    cell = lambda text: text.replace("|", "\\|")  # noqa: E731 - "|u|" inside a table cell
    rows += [
        f"| {c['backend']} | {c['id']} | {cell(c['claim'])} | {verdict[c['held']]} | "
        f"{cell(c['measured'])} |"
        for c in claims
    ]
    return "\n".join(rows)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--backends", nargs="+", default=["ideal", "pybullet"], choices=["ideal", "pybullet"]
    )
    parser.add_argument("--out", default="outputs/reproduction")
    parser.add_argument(
        "--duration", type=float, default=None, help="simulated seconds per run (default: full)"
    )
    parser.add_argument(
        "--no-video", action="store_true", help="skip the MP4 of PyBullet Example B"
    )
    parser.add_argument(
        "--controllers", nargs="+", default=list(CONTROLLERS), choices=list(CONTROLLERS)
    )
    parser.add_argument(
        "--no-sensitivity", action="store_true", help="skip the gamma/W sensitivity of B3"
    )
    parser.add_argument(
        "--docs", default=None, help="also copy the README's figures into this folder"
    )
    args = parser.parse_args(argv)
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    results, claims, written = {}, [], []
    for backend in args.backends:
        traces = {}
        for scenario, ctrls in (
            ("example_a", args.controllers),
            ("example_b", [c for c in args.controllers if c == "dmpc"] or args.controllers[:1]),
        ):
            for ctrl in ctrls:
                video = None
                if backend == "pybullet" and scenario == "example_b" and not args.no_video:
                    from nmm_envs.render.video import VideoRecorder

                    video = VideoRecorder(out / "example_b_pybullet.mp4", fps=2)
                try:
                    tr = run_episode(scenario, ctrl, backend, duration=args.duration, video=video)
                finally:
                    if video is not None:
                        video.close()
                        written.append(
                            video.path if hasattr(video, "path") else out / "example_b_pybullet.mp4"
                        )
                traces[(scenario, ctrl)] = tr
                results[(backend, scenario, ctrl)] = metrics(tr, SCENARIOS[scenario]().u_max)
        for scenario in ("example_a", "example_b"):
            runs = [tr for (s, _), tr in traces.items() if s == scenario]
            if not runs:
                continue
            sc = SCENARIOS[scenario]()
            tag = f"{scenario}_{backend}"
            for tr in runs:
                written.append(
                    plots.trajectory_figure(tr, sc, out / f"{tag}_{tr.controller}_trajectories.png")
                )
            written.append(plots.error_figure(runs, "position", out / f"{tag}_tracking_errors.png"))
            written.append(plots.error_figure(runs, "velocity", out / f"{tag}_velocity_errors.png"))
            written.append(
                plots.neighbour_figure(
                    runs, "position", out / f"{tag}_neighbour_position_errors.png"
                )
            )
            written.append(
                plots.neighbour_figure(
                    runs, "velocity", out / f"{tag}_neighbour_velocity_errors.png"
                )
            )
            written.append(plots.sync_figure(runs, out / f"{tag}_sync_errors.png"))
            written.append(plots.input_figure(runs, sc.u_max, out / f"{tag}_inputs.png"))
        claims += check_claims(results, backend)
    sens = [] if args.no_sensitivity else sensitivity(args.backends, duration=args.duration)
    table, claim_md = markdown_table(results), claims_table(claims)
    sens_md = (
        "\n\n## B3 sensitivity: largest EE |sigma_i - sigma_j| after 10 s (DMPC, Example B; "
        "* = the defaults)\n\n" + sensitivity_table(sens)
        if sens
        else ""
    )
    (out / "metrics.md").write_text(
        "# Reproduction metrics\n\n" + table + "\n\n## Claims\n\n" + claim_md + sens_md + "\n"
    )
    (out / "metrics.json").write_text(
        json.dumps(
            {
                "runs": [
                    {"backend": b, "scenario": s, "controller": c, **m}
                    for (b, s, c), m in results.items()
                ],
                "claims": claims,
                "b3_sensitivity": sens,
            },
            indent=2,
            default=float,
        )
    )
    print(table)
    print()
    print(claim_md)
    print(sens_md)
    if args.docs:
        docs = pathlib.Path(args.docs)
        docs.mkdir(parents=True, exist_ok=True)
        copied = [
            shutil.copy2(out / name, docs / name)
            for name in README_FIGURES
            if (out / name).is_file()
        ]
        print(f"copied {len(copied)} README figures to {docs}")
    print(f"\nwrote {len(written) + 2} files to {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
