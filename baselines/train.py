"""Train PPO or SAC (stable-baselines3) on the cooperative-transport envs.

Two modes:

* ``shared`` (parameter sharing): one policy acts for every agent; the vector env's slots are
  the agents of ``--n-envs`` envs of one natively batched env
  (:class:`baselines.sb3_env.BatchAgentVecEnv`, ``--n-envs`` x n slots in one numpy step),
  each agent is rewarded with its own reward. ``--total-steps`` counts agent transitions.
* ``central``: one policy on the Gymnasium joint view (``n * size`` observation, ``4 n``
  action, team-mean reward); ``--total-steps`` counts team steps.

Output directory ``--out``: ``policy.pt`` + ``policy.json`` (shared mode: the data-only
checkpoint of the final actor, what :class:`policies.learned.LearnedPolicy` loads by default),
``best/`` (the same for the best evaluation with ``--eval-every``), ``eval.csv``,
``model.zip`` (the final SB3 model, pickled: loadable only with ``allow_pickle=True``),
``config.json`` (every CLI argument, the spaces, the scenario and observation layout,
versions, wall time),
``model.obs_norm.npz`` with ``--normalize`` (the observation statistics the policy needs at
inference), ``checkpoints/`` every ``--checkpoint-every`` steps, and ``tb/`` (TensorBoard) when
tensorboard is installed. Load the result with :class:`policies.learned.LearnedPolicy`.

Examples
--------
::

    python -m baselines.train --algo ppo --mode shared --scenario example_a --backend ideal \\
        --total-steps 150000 --n-envs 4 --max-cycles 200 --out runs/ppo_a
    python -m baselines.train --algo sac --mode central --scenario procedural --total-steps 20000
    # the shipped checkpoint (baselines/checkpoints/ppo_shared_mixture/README.md): one policy
    # for teams of 2..8 on a mixture of batched ideal envs, data-only export in runs/ship
    python -m baselines.train --mixture default --max-cycles 400 --stagger --init-noise 0.1 \\
        --total-steps 3000000 --n-steps 8 --batch-size 1736 --n-epochs 10 \\
        --learning-rate 7e-4 --gamma 0.95 --log-std-init -1.5 --pi-arch 32,32 --normalize \\
        --no-norm-obs --obs-transform tracking_scaled --actuators robust \\
        --train-reward bounded --eval-every 500000 --out runs/ship --no-progress --seed 0
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import platform
import sys
import time
import warnings
from pathlib import Path

import numpy as np

from baselines.actuators import ACTUATOR_PRESETS
from policies.learned import OBS_TRANSFORMS

__all__ = ["build_parser", "main", "train"]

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


def _progress_callback(total: int):
    from stable_baselines3.common.callbacks import BaseCallback
    from tqdm.auto import tqdm

    class TqdmCallback(BaseCallback):
        """A tqdm bar over SB3 timesteps, with the running mean episode reward."""

        def _on_training_start(self) -> None:
            # SB3 finishes the rollout that crosses ``total``: on-policy algorithms run whole
            # rollouts of n_steps x num_envs, so the bar's total is rounded up to them
            chunk = getattr(self.model, "n_steps", 1) * self.training_env.num_envs
            done = self.model.num_timesteps
            real = done + -(-(total - done) // chunk) * chunk if total > done else done
            self.bar = tqdm(total=real, initial=done, unit="step", desc="train",
                            dynamic_ncols=True)
            self._last_post = 0.0

        def _on_step(self) -> bool:
            if self.model.num_timesteps > self.bar.total:  # off-policy overrun: grow, never pass
                self.bar.total = self.model.num_timesteps
            self.bar.update(self.model.num_timesteps - self.bar.n)
            now = time.perf_counter()
            buf = self.model.ep_info_buffer
            if buf and now - self._last_post > 1.0:
                self.bar.set_postfix(ep_rew=f"{np.mean([e['r'] for e in buf]):.1f}")
                self._last_post = now
            return True

        def _on_training_end(self) -> None:
            self.bar.close()

    return TqdmCallback()


def _checkpoint_callback(every: int, n_slots: int, path: Path):
    from stable_baselines3.common.callbacks import CheckpointCallback

    from policies.learned import save_obs_norm

    class Checkpoints(CheckpointCallback):
        """SB3's CheckpointCallback; also writes the observation statistics with --normalize."""

        def _on_step(self) -> bool:
            out = super()._on_step()
            norm = self.model.get_vec_normalize_env()
            if self.n_calls % self.save_freq == 0 and norm is not None:
                save_obs_norm(Path(self._checkpoint_path(extension="zip")), norm)
            return out

    return Checkpoints(save_freq=max(every // n_slots, 1), save_path=str(path), name_prefix="model")


def _make_venv(args):
    """The training vector env and (layout, scenario label) of what it trains on."""
    from baselines.rewards import TRAINING_REWARDS
    from baselines.sb3_env import env_kwargs, make_central_vec_env, make_shared_vec_env

    reward_fn = TRAINING_REWARDS[args.train_reward]
    if reward_fn is not None and args.mode != "shared":
        raise SystemExit("--train-reward needs --mode shared")
    extra = {}
    if args.reward:
        from nmm_envs.task.transport import RewardWeights

        extra["reward_weights"] = RewardWeights(**args.reward)
    if args.mixture is not None:
        from baselines.mixture import DEFAULT_MIXTURE, make_mixture_vec_env

        if args.mode != "shared":
            raise SystemExit("--mixture needs --mode shared (one policy for every team size)")
        spec = DEFAULT_MIXTURE if args.mixture == "default" else args.mixture
        venv = make_mixture_vec_env(
            spec, neighbour_slots=args.neighbour_slots or 4, backend=args.backend,
            max_cycles=args.max_cycles, init_noise=args.init_noise,
            preview_horizon=args.preview_horizon, obstacle_slots=args.obstacle_slots,
            reward_fn=reward_fn, stagger=args.stagger,
            actuators=ACTUATOR_PRESETS[args.actuators], **extra,
        )
        return venv, venv.parts[0].observation_layout, f"mixture({spec})"
    kwargs = env_kwargs(
        args.scenario,
        backend=args.backend,
        max_cycles=args.max_cycles,
        init_noise=args.init_noise,
        n_robots=args.n_robots,
        preview_horizon=args.preview_horizon,
        obstacle_slots=args.obstacle_slots,
    )
    kwargs.update(extra, neighbour_slots=args.neighbour_slots)
    if args.mode == "shared":
        venv = make_shared_vec_env(args.n_envs, **kwargs)
        venv.reward_fn, venv.stagger = reward_fn, args.stagger
        venv.actuators = ACTUATOR_PRESETS[args.actuators]
        base = venv.env
    else:
        venv = make_central_vec_env(args.n_envs, **kwargs)
        base = venv.envs[0].unwrapped.par_env
    return venv, base.observation_layout, base.scenario.name


def _make_model(args, venv):
    from stable_baselines3 import PPO, SAC

    tb = None
    if not args.no_tensorboard and importlib.util.find_spec("tensorboard") is not None:
        tb = str(args.out / "tb")
    common = dict(
        learning_rate=args.learning_rate,
        gamma=args.gamma,
        seed=args.seed,
        device=args.device,
        verbose=args.verbose,
        tensorboard_log=tb,
    )
    extra = {} if args.log_std_init is None else {"log_std_init": args.log_std_init}
    if args.algo == "ppo":
        return PPO(
            "MlpPolicy",
            venv,
            n_steps=args.n_steps,
            batch_size=args.batch_size or 64,
            n_epochs=args.n_epochs,
            ent_coef=args.ent_coef,
            gae_lambda=args.gae_lambda,
            clip_range=args.clip_range,
            policy_kwargs=dict(
                net_arch=dict(pi=args.net_arch if args.pi_arch is None else args.pi_arch,
                              vf=args.net_arch),
                **extra,
            ),
            **common,
        )
    return SAC(
        "MlpPolicy",
        venv,
        buffer_size=args.buffer_size,
        batch_size=args.batch_size or 256,
        learning_starts=args.learning_starts,
        policy_kwargs=dict(net_arch=list(args.net_arch), **extra),
        **common,
    )


def _versions() -> dict:
    import stable_baselines3
    import torch

    import nmm_envs

    return {
        "nmm_envs": nmm_envs.__version__,
        "stable_baselines3": stable_baselines3.__version__,
        "torch": torch.__version__,
        "numpy": np.__version__,
        "python": platform.python_version(),
    }


def train(argv: list[str] | None = None) -> Path:
    """Run one training from CLI-style arguments; returns the output directory.

    Parameters
    ----------
    argv : list of str, optional
        Arguments as on the command line (default ``sys.argv[1:]``).

    Returns
    -------
    Path
        The output directory holding ``model.zip`` and ``config.json``.
    """
    args = build_parser().parse_args(argv)
    try:
        import stable_baselines3  # noqa: F401
        import torch
    except ImportError as exc:  # pragma: no cover - depends on the install
        raise ImportError(
            'training needs stable-baselines3 and torch: pip install "nmm_envs[rl]"'
        ) from exc
    from stable_baselines3.common.callbacks import CallbackList
    from stable_baselines3.common.utils import set_random_seed
    from stable_baselines3.common.vec_env import VecNormalize

    from baselines.sb3_env import VecTransformObservation
    from policies.learned import save_obs_norm
    from policies.learned_format import export_sb3_actor

    if args.out is None:
        name = args.scenario.replace(":", "_")
        args.out = Path("runs") / f"{args.algo}_{args.mode}_{name}_{args.backend}_s{args.seed}"
    args.out.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(args.threads)
    set_random_seed(args.seed)
    warnings.filterwarnings("ignore", message="initial state adjusted")

    venv, layout, scenario_label = _make_venv(args)
    n_teams = _n_teams(venv)
    if args.obs_transform != "none":
        venv = VecTransformObservation(venv, layout, args.obs_transform)
    if args.normalize:
        venv = VecNormalize(
            venv, norm_obs=not args.no_norm_obs, norm_reward=not args.no_norm_reward,
            gamma=args.gamma,
        )
    model = _make_model(args, venv)  # seeds SB3, torch, the action space and the envs
    command = "python -m baselines.train " + " ".join(argv if argv is not None else sys.argv[1:])

    def export(out_dir: Path, extra: dict | None = None) -> None:
        if args.mode == "shared":
            export_sb3_actor(model, out_dir, layout, args.obs_transform,
                             model.get_vec_normalize_env(),
                             extra={"command": command, **(extra or {})})

    callbacks = []
    if not args.no_progress:
        callbacks.append(_progress_callback(args.total_steps))
    if args.checkpoint_every > 0:
        callbacks.append(
            _checkpoint_callback(args.checkpoint_every, venv.num_envs, args.out / "checkpoints")
        )
    evaluator = None
    if args.eval_every > 0 and args.mode == "shared":
        evaluator = _eval_callback(args, layout, export)
        callbacks.append(evaluator)
    start = time.perf_counter()
    model.learn(total_timesteps=args.total_steps, callback=CallbackList(callbacks))
    wall = time.perf_counter() - start

    model_path = args.out / "model.zip"
    model.save(model_path)
    if args.normalize and not args.no_norm_obs:
        save_obs_norm(model_path, venv)
    budget = {"agent_steps": int(model.num_timesteps),
              "team_steps": int(model.num_timesteps * n_teams // venv.num_envs),
              "wall_time_s": round(wall, 2)}
    export(args.out, budget)
    config = {key: (str(v) if isinstance(v, Path) else v) for key, v in sorted(vars(args).items())}
    config.update(
        scenario_name=scenario_label,
        n_robots=layout.n,
        layout={"n": layout.n, "k": layout.k, "H": layout.H, "K": layout.K, "size": layout.size,
                "neighbour_slots": layout.neighbour_slots},
        observation_shape=list(model.observation_space.shape),
        action_shape=list(model.action_space.shape),
        num_timesteps=budget["agent_steps"],
        team_steps=budget["team_steps"],
        wall_time_s=budget["wall_time_s"],
        steps_per_s=round(model.num_timesteps / max(wall, 1e-9), 1),
        versions=_versions(),
        command=command,
        created=time.strftime("%Y-%m-%dT%H:%M:%S%z"),
    )
    if evaluator is not None and evaluator.history:
        config["final_eval"] = evaluator.history[-1]
    (args.out / "config.json").write_text(json.dumps(config, indent=2) + "\n")
    venv.close()
    return args.out


def _n_teams(venv) -> int:
    """How many envs (teams) a shared or mixture vector env steps (central: its num_envs)."""
    parts = getattr(venv, "parts", None)
    if parts is not None:
        return sum(p.env.num_envs for p in parts)
    inner = getattr(venv, "env", None)
    return inner.num_envs if inner is not None else venv.num_envs


def _eval_callback(args, layout, export):
    from baselines.train_eval import EvalCallback

    best = {"key": None}

    def keep_best(cb, res) -> None:
        row = cb.history[-1]
        key = (row["success"], -row["rms_ee"])
        if best["key"] is None or key > best["key"]:
            best["key"] = key
            export(args.out / "best", {"agent_steps": row["agent_steps"], "eval": row})

    return EvalCallback(args.eval_every, args.out / "eval.csv", layout, args.obs_transform,
                        layout.neighbour_slots, args.eval_episodes, args.eval_max_cycles,
                        on_eval=keep_best)


def main(argv: list[str] | None = None) -> int:
    """Console entry point: train, print where the model went."""
    out = train(argv)
    print(f"saved {out / 'policy.pt'}, {out / 'policy.json'} (data-only), {out / 'model.zip'} "
          f"(SB3, pickled) and {out / 'config.json'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
