"""The command line of ``python -m baselines.train``: its arguments, their parsing and checks.

:func:`build_parser` is the one home of the training options; :mod:`baselines.train` runs them.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from baselines.actuators import ACTUATOR_PRESETS
from policies.learned import OBS_TRANSFORMS

__all__ = ["ALGOS", "MODES", "build_parser"]

ALGOS = ("ppo", "sac")
MODES = ("shared", "central")


def _scenario_arg(value: str) -> str:
    if value in ("example_a", "example_b", "procedural"):
        return value
    if value.startswith("procedural:"):
        try:
            int(value.split(":", 1)[1])
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"bad scenario {value!r}: use procedural:SEED with an integer SEED"
            ) from None
        return value
    raise argparse.ArgumentTypeError(
        f"unknown scenario {value!r}; choose example_a, example_b, procedural or procedural:SEED"
    )


def _positive(value: str) -> int:
    v = int(value)
    if v < 1:
        raise argparse.ArgumentTypeError(f"must be a positive integer, got {value}")
    return v


def _net_arch(value: str) -> list[int]:
    try:
        sizes = [int(s) for s in value.split(",") if s.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"--net-arch takes sizes like 64,64, got {value!r}"
        ) from None
    if not sizes or min(sizes) < 1:
        raise argparse.ArgumentTypeError(f"--net-arch takes positive sizes, got {value!r}")
    return sizes


def _pi_arch(value: str) -> list[int]:
    return [] if value == "linear" else _net_arch(value)


def _reward_weights(value: str) -> dict:
    from dataclasses import fields

    from nmm_envs.task.transport import RewardWeights

    names = {f.name for f in fields(RewardWeights)}
    out = {}
    for item in (v.strip() for v in value.split(",") if v.strip()):
        key, _, num = item.partition("=")
        if key not in names:
            raise argparse.ArgumentTypeError(
                f"unknown reward weight {key!r}; choose {sorted(names)}"
            )
        try:
            out[key] = float(num)
        except ValueError:
            raise argparse.ArgumentTypeError(f"reward weight {item!r} needs a number") from None
    return out


def build_parser() -> argparse.ArgumentParser:
    """The CLI of ``python -m baselines.train``."""
    p = argparse.ArgumentParser(
        prog="python -m baselines.train",
        description="Train PPO/SAC (stable-baselines3) on nmm_envs cooperative transport.",
    )
    p.add_argument("--algo", choices=ALGOS, default="ppo")
    p.add_argument(
        "--mode",
        choices=MODES,
        default="shared",
        help="shared: one policy for every agent "
        "(parameter sharing); central: one policy on the joint Gymnasium view",
    )
    p.add_argument(
        "--scenario",
        type=_scenario_arg,
        default="example_a",
        help="example_a, example_b, procedural:SEED (one scenario) or procedural (a new one "
        "every reset, as Procedural-v0)",
    )
    p.add_argument("--backend", choices=("ideal", "pybullet"), default="ideal")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--total-steps",
        type=_positive,
        default=100_000,
        help="SB3 timesteps: agent transitions in shared mode, team steps in central mode",
    )
    p.add_argument("--n-envs", type=_positive, default=1, help="parallel env copies")
    p.add_argument("--out", type=Path, default=None, help="output dir (default runs/<name>)")
    p.add_argument(
        "--max-cycles",
        type=_positive,
        default=None,
        help="episode length in steps (default: the scenario's; shorter helps training)",
    )
    p.add_argument("--n-robots", type=_positive, default=3, help="team size of 'procedural'")
    p.add_argument("--init-noise", type=float, default=0.0, help="std of initial positions, m")
    p.add_argument("--preview-horizon", type=int, default=5)
    p.add_argument("--obstacle-slots", type=int, default=4)
    p.add_argument(
        "--mixture",
        default=None,
        help="shared mode: train on a mixture of batched envs, NAME:ENVS items (example_a, "
        "example_b, proc2..proc8), e.g. 'example_a:48,proc5:20'; 'default' is "
        "baselines.mixture.DEFAULT_MIXTURE. Overrides --scenario/--n-envs/--n-robots",
    )
    p.add_argument(
        "--neighbour-slots",
        type=_positive,
        default=None,
        help="K nearest graph neighbours in the observation (team-size independent; default "
        "4 with --mixture, else the full n-1 layout)",
    )
    p.add_argument(
        "--reward",
        type=_reward_weights,
        default=None,
        help="reward weights to override, e.g. 'delivery=1,failure=2' (RewardWeights fields)",
    )
    p.add_argument(
        "--train-reward",
        choices=("env", "bounded"),
        default="env",
        help="shared mode on the batched env: the env's reward, or 'bounded' (positive "
        "per-step tracking reward, so failing forfeits reward; baselines.rewards)",
    )
    p.add_argument(
        "--stagger",
        action="store_true",
        help="batched env: cut every env's first episode at a random step so that episodes "
        "are desynchronised (otherwise each rollout holds one phase of the episode)",
    )
    p.add_argument(
        "--actuators",
        choices=tuple(ACTUATOR_PRESETS),
        default="none",
        help="batched env: training-time actuator randomisation (per-episode command gain, "
        "team coupling of the EE commands and lag; baselines.actuators). 'robust': gain "
        "0.7-1.3, coupling 0-0.8, lag 0.5-1",
    )
    p.add_argument(
        "--eval-every",
        type=int,
        default=0,
        help="shared mode: evaluate on the suite's tasks (ideal backend) every K agent steps, "
        "rows in eval.csv (0: off)",
    )
    p.add_argument("--eval-episodes", type=_positive, default=None,
                   help="episodes per task per evaluation (default: the suite's)")
    p.add_argument("--eval-max-cycles", type=_positive, default=None,
                   help="cap evaluation episodes (default: full length)")
    p.add_argument("--net-arch", type=_net_arch, default=[64, 64], help="hidden sizes, e.g. 64,64")
    p.add_argument(
        "--pi-arch",
        type=_pi_arch,
        default=None,
        help="PPO: hidden sizes of the policy alone ('linear': none, the action mean is a "
        "linear map of the normalised observation); the value net keeps --net-arch",
    )
    p.add_argument("--learning-rate", type=float, default=3e-4)
    p.add_argument("--gamma", type=float, default=0.99)
    p.add_argument("--batch-size", type=_positive, default=None, help="PPO 64, SAC 256")
    p.add_argument("--n-steps", type=_positive, default=256, help="PPO rollout length per slot")
    p.add_argument("--n-epochs", type=_positive, default=10, help="PPO epochs per rollout")
    p.add_argument("--gae-lambda", type=float, default=0.95, help="PPO GAE lambda")
    p.add_argument("--clip-range", type=float, default=0.2, help="PPO clip range")
    p.add_argument("--ent-coef", type=float, default=0.0, help="PPO entropy coefficient")
    p.add_argument(
        "--log-std-init",
        type=float,
        default=None,
        help="initial log std of the Gaussian policy (SB3 default: PPO 0, SAC -3)",
    )
    p.add_argument("--buffer-size", type=_positive, default=100_000, help="SAC replay size")
    p.add_argument("--learning-starts", type=int, default=100, help="SAC warm-up steps")
    p.add_argument(
        "--obs-transform",
        choices=OBS_TRANSFORMS,
        default="none",
        help="relative: zero the features that grow along the path (absolute positions, own "
        "path parameters, time left; neighbours' path parameters made relative), see "
        "policies.learned.transform_observation; tracking: only own velocities and the "
        "references relative to the own positions; tracking_scaled: the same divided by fixed "
        "physical scales (use with --no-norm-obs)",
    )
    p.add_argument(
        "--normalize",
        action="store_true",
        help="VecNormalize observations and rewards (observation stats saved with the model)",
    )
    p.add_argument(
        "--no-norm-obs",
        action="store_true",
        help="with --normalize: normalise rewards only, not observations",
    )
    p.add_argument(
        "--no-norm-reward",
        action="store_true",
        help="with --normalize: normalise observations only, not rewards",
    )
    p.add_argument(
        "--checkpoint-every", type=int, default=0, help="save a checkpoint every K steps (0: off)"
    )
    p.add_argument("--threads", type=_positive, default=1, help="torch CPU threads")
    p.add_argument("--device", default="cpu", help="torch device (cpu, cuda, auto)")
    p.add_argument("--no-progress", action="store_true", help="no tqdm progress bar")
    p.add_argument("--no-tensorboard", action="store_true", help="skip TensorBoard logging")
    p.add_argument("--verbose", type=int, default=0, help="SB3 verbosity (0, 1, 2)")
    return p
