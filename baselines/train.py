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

import importlib.util
import json
import platform
import sys
import time
import warnings
from pathlib import Path

import numpy as np

from baselines.actuators import ACTUATOR_PRESETS
from baselines.train_args import build_parser

__all__ = ["build_parser", "main", "train"]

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
