"""MAPPO (PPO with a centralised critic) from TorchRL components, exported as a data checkpoint.

The env is a mixture of natively batched ideal envs of one team size (ExampleA, ExampleB and
procedural teams of 3 robots, ``neighbour_slots=4``; the centralised critic needs a fixed team
size), reused from :mod:`baselines.mixture` with its training reward (``bounded``,
:mod:`baselines.rewards`), staggered first episodes and actuator randomisation
(:mod:`baselines.actuators`). :class:`TransportTorchEnv` presents it to TorchRL: batch size
``[B]`` (teams), an ``"agents"`` group with the ``tracking_scaled`` observation
(:func:`policies.learned.transform_observation`), action and reward of every agent, and
team-level ``done`` / ``terminated`` / ``truncated``. An env that ends in a step reports its
last observation under ``"next"`` (a truncation is bootstrapped from it) and resumes from the
new episode's first observation at the partial reset the collector asks for.

Learning: a shared-parameter, decentralised :class:`~torchrl.modules.MultiAgentMLP` actor with
a state-independent log std feeds a :class:`~torchrl.modules.ProbabilisticActor` with a
:class:`~torchrl.modules.TanhNormal`; the critic is a
``MultiAgentMLP(centralized=True, share_params=True)`` on the joint observation of the team with
one output per agent, of which agent i reads the i-th (its own reward's value); a
:class:`~torchrl.collectors.Collector`, :class:`~torchrl.objectives.value.GAE` and
:class:`~torchrl.objectives.ClipPPOLoss`. ``--total-steps`` counts agent transitions (as
``baselines.train``).

The deterministic actor (``tanh`` of the TanhNormal's loc) is written with
:func:`policies.learned_format.export_mlp_actor` (``algo: "mappo"``, ``head: "tanh"``); it
reads only the own tracking features, so :class:`policies.learned.LearnedPolicy` runs it on
teams of any size.

Example
-------
::

    python -m baselines.mappo --total-steps 3000000 --out runs/mappo --seed 0
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path

import numpy as np

try:
    import torch
    from tensordict import TensorDict
    from tensordict.nn import AddStateIndependentNormalScale, TensorDictModule
    from tensordict.nn import TensorDictSequential as Seq
    from torchrl.collectors import Collector
    from torchrl.data import Bounded, Categorical, Composite, Unbounded
    from torchrl.envs import EnvBase
    from torchrl.modules import MultiAgentMLP, ProbabilisticActor, TanhNormal
    from torchrl.objectives import ClipPPOLoss, ValueEstimators
except ImportError as exc:  # pragma: no cover - depends on the install
    raise ImportError('MAPPO needs torchrl >= 0.15: pip install "nmm_envs[mappo]" (install '
                      "torch==2.13.0 first for the CPU build)") from exc

from baselines.actuators import ACTUATOR_PRESETS
from baselines.mixture import make_mixture_vec_env
from baselines.rewards import bounded_tracking_reward
from policies.learned import transform_observation
from policies.learned_format import export_mlp_actor

__all__ = ["TransportTorchEnv", "build_parser", "export_mappo_actor", "main", "make_modules",
           "train"]

OBS = ("agents", "observation")
ACTION = ("agents", "action")
REWARD = ("agents", "reward")
OBS_TRANSFORM = "tracking_scaled"


class TransportTorchEnv(EnvBase):
    """A TorchRL env over a :class:`~baselines.mixture.MixtureVecEnv` of equal team sizes.

    Parameters
    ----------
    venv : MixtureVecEnv
        Its components all have ``n_agents`` robots and one observation layout.
    n_agents : int
        The team size.
    layout : ObservationLayout
        The per-agent layout (for the observation transform).
    reward_scale : float
        Factor on the training reward.
    """

    def __init__(self, venv, n_agents: int, layout, reward_scale: float = 1.0):
        self.venv, self.n, self.layout = venv, int(n_agents), layout
        self.reward_scale = float(reward_scale)
        B = venv.num_envs // self.n
        super().__init__(batch_size=torch.Size([B]), device="cpu")
        shape = (B, self.n)
        self.observation_spec = Composite(
            agents=Composite(observation=Unbounded((*shape, layout.size)), shape=shape),
            shape=(B,))
        self.action_spec = Composite(
            agents=Composite(action=Bounded(-1.0, 1.0, (*shape, 4)), shape=shape), shape=(B,))
        self.reward_spec = Composite(
            agents=Composite(reward=Unbounded((*shape, 1)), shape=shape), shape=(B,))
        flag = Categorical(2, (B, 1), dtype=torch.bool)
        self.done_spec = Composite(done=flag, terminated=flag.clone(), truncated=flag.clone(),
                                   shape=(B,))
        self._obs = None
        self.episode_rewards: list[float] = []  # mean per-agent return of finished episodes

    def _features(self, obs: np.ndarray) -> torch.Tensor:
        x = transform_observation(obs.reshape(-1, self.n, self.layout.size), self.layout,
                                  OBS_TRANSFORM)
        return torch.as_tensor(np.asarray(x, np.float32))

    def _agents(self, **entries) -> TensorDict:
        return TensorDict(entries, batch_size=(*self.batch_size, self.n))

    def _reset(self, tensordict=None, **kwargs):
        if self._obs is None or tensordict is None or "_reset" not in tensordict.keys():
            self._obs = self.venv.reset()
        # the envs asked to reset were reset in the step that ended them: self._obs holds
        # their first observation and every other env's current one
        td = TensorDict({"agents": self._agents(observation=self._features(self._obs))},
                        batch_size=self.batch_size)
        for key in ("done", "terminated", "truncated"):
            td.set(key, torch.zeros((*self.batch_size, 1), dtype=torch.bool))
        return td

    def _step(self, tensordict):
        act = tensordict.get(ACTION).detach().numpy().reshape(-1, 4)
        obs, rew, dones, infos = self.venv.step(act)
        n, B = self.n, self.batch_size[0]
        self._obs = obs
        nxt = np.array(obs, np.float32, copy=True)
        done = dones.reshape(B, n)[:, 0]
        trunc = np.zeros(B, bool)
        for e in np.nonzero(done)[0]:
            for i in range(n):
                nxt[e * n + i] = infos[e * n + i]["terminal_observation"]
            info = infos[e * n]
            trunc[e] = info.get("TimeLimit.truncated", False)
            if "episode" in info:
                self.episode_rewards.append(
                    float(np.mean([infos[e * n + i]["episode"]["r"] for i in range(n)])))
        term = done & ~trunc
        reward = torch.as_tensor(rew.reshape(B, n, 1) * self.reward_scale, dtype=torch.float32)
        return TensorDict({
            "agents": self._agents(observation=self._features(nxt), reward=reward),
            "done": torch.as_tensor(done[:, None]),
            "terminated": torch.as_tensor(term[:, None]),
            "truncated": torch.as_tensor(trunc[:, None]),
        }, batch_size=self.batch_size)

    def _set_seed(self, seed):
        self.venv.seed(seed)
        self._obs = None


def make_modules(size: int, n_agents: int, hidden=(32, 32), critic_hidden=(64, 64),
                 log_std_init: float = -1.5):
    """The actor (``ProbabilisticActor``), its MLP and the centralised critic.

    Returns
    -------
    (ProbabilisticActor, MultiAgentMLP, TensorDictModule)
    """
    mlp = MultiAgentMLP(size, 4, n_agents, centralized=False, share_params=True,
                        depth=len(hidden), num_cells=list(hidden), activation_class=torch.nn.Tanh)
    with torch.no_grad():  # small initial means, as SB3's 0.01-gain action head
        mlp.params[str(2 * len(hidden)), "weight"].mul_(0.01)
        mlp.params[str(2 * len(hidden)), "bias"].zero_()
    net = torch.nn.Sequential(mlp, AddStateIndependentNormalScale(4, init_value=log_std_init))
    actor = ProbabilisticActor(
        TensorDictModule(net, in_keys=[OBS], out_keys=[("agents", "loc"), ("agents", "scale")]),
        in_keys=[("agents", "loc"), ("agents", "scale")], out_keys=[ACTION],
        distribution_class=TanhNormal, distribution_kwargs={"low": -1.0, "high": 1.0},
        return_log_prob=True, log_prob_key=("agents", "action_log_prob"))
    vnet = MultiAgentMLP(size, n_agents, n_agents, centralized=True, share_params=True,
                         depth=len(critic_hidden), num_cells=list(critic_hidden),
                         activation_class=torch.nn.Tanh)
    own = TensorDictModule(lambda v: torch.diagonal(v, dim1=-2, dim2=-1).unsqueeze(-1),
                           in_keys=[("agents", "values")], out_keys=[("agents", "state_value")])
    critic = Seq(TensorDictModule(vnet, in_keys=[OBS], out_keys=[("agents", "values")]), own)
    return actor, mlp, critic


def actor_layers(mlp: MultiAgentMLP) -> list:
    """``(weight, bias)`` of every Linear of a shared-parameter actor MLP, in order."""
    p = mlp.params
    names = sorted({k[0] for k in p.keys(True, True)}, key=int)
    return [(p[k, "weight"].detach().clone(), p[k, "bias"].detach().clone()) for k in names]


def export_mappo_actor(mlp: MultiAgentMLP, out, layout, extra: dict | None = None):
    """Write the deterministic actor (tanh of the loc) as a data-only checkpoint in ``out``."""
    return export_mlp_actor(actor_layers(mlp), out, layout, algo="mappo", activation="tanh",
                            head="tanh", obs_transform=OBS_TRANSFORM, extra=extra)


def build_parser() -> argparse.ArgumentParser:
    """The CLI's argument parser (see the module docstring)."""
    p = argparse.ArgumentParser(prog="python -m baselines.mappo", description=__doc__.split(
        "\n")[0], formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--total-steps", type=int, default=3_000_000, help="agent transitions")
    p.add_argument("--out", type=Path, required=True, help="output folder")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--envs", type=int, default=64, help="envs per component (3 components)")
    p.add_argument("--components", default="example_a,example_b,proc3",
                   help="mixture components, all with 3 robots")
    p.add_argument("--n-steps", type=int, default=12, help="rollout length per env")
    p.add_argument("--epochs", type=int, default=10)
    p.add_argument("--minibatch", type=int, default=576, help="team steps per minibatch")
    p.add_argument("--lr", type=float, default=7e-4)
    p.add_argument("--gamma", type=float, default=0.95)
    p.add_argument("--lmbda", type=float, default=0.95)
    p.add_argument("--clip", type=float, default=0.2)
    p.add_argument("--max-grad-norm", type=float, default=0.5)
    p.add_argument("--reward-scale", type=float, default=0.1)
    p.add_argument("--log-std-init", type=float, default=-1.5)
    p.add_argument("--hidden", default="32,32", help="actor hidden sizes")
    p.add_argument("--critic-hidden", default="64,64")
    p.add_argument("--max-cycles", type=int, default=400)
    p.add_argument("--init-noise", type=float, default=0.1)
    p.add_argument("--actuators", choices=sorted(ACTUATOR_PRESETS), default="robust")
    p.add_argument("--no-progress", action="store_true", help="no tqdm progress bar")
    return p


def _sizes(text: str) -> tuple[int, ...]:
    return tuple(int(s) for s in str(text).split(",") if s.strip())


def train(args) -> dict:
    """Train as ``args`` say (see :func:`build_parser`); write the checkpoint to ``args.out``.

    Returns
    -------
    dict
        The run's config (also ``config.json``): arguments, budget, wall time, versions.
    """
    import tensordict
    import torchrl
    from tqdm.auto import tqdm

    torch.manual_seed(args.seed)
    t0 = time.perf_counter()
    spec = [(name, args.envs) for name in args.components.split(",")]
    venv = make_mixture_vec_env(spec, neighbour_slots=4, reward_fn=bounded_tracking_reward,
                                stagger=True, actuators=ACTUATOR_PRESETS[args.actuators],
                                backend="ideal", max_cycles=args.max_cycles,
                                init_noise=args.init_noise)
    parts = venv.parts if hasattr(venv, "parts") else None
    layout = (parts[0] if parts else venv).observation_layout
    n = layout.n
    if any(p.n_agents != n for p in parts or ()):
        raise ValueError("every mixture component needs the same team size (centralised critic)")
    env = TransportTorchEnv(venv, n, layout, reward_scale=args.reward_scale)
    env.set_seed(args.seed)
    actor, mlp, critic = make_modules(layout.size, n, _sizes(args.hidden),
                                      _sizes(args.critic_hidden), args.log_std_init)
    B = env.batch_size[0]
    frames = B * args.n_steps
    iters = max(1, -(-args.total_steps // (frames * n)))
    collector = Collector(env, actor, frames_per_batch=frames,
                                  total_frames=iters * frames,
                                  auto_register_policy_transforms=False)
    loss = ClipPPOLoss(actor, critic, clip_epsilon=args.clip, entropy_bonus=False,
                       normalize_advantage=True, normalize_advantage_exclude_dims=(-2,),
                       loss_critic_type="smooth_l1")
    loss.set_keys(reward=REWARD, action=ACTION, value=("agents", "state_value"),
                  done=("agents", "done"), terminated=("agents", "terminated"),
                  sample_log_prob=("agents", "action_log_prob"))
    loss.make_value_estimator(ValueEstimators.GAE, gamma=args.gamma, lmbda=args.lmbda)
    optim = torch.optim.Adam(loss.parameters(), lr=args.lr)
    bar = tqdm(total=iters * frames * n, unit="step", desc="mappo", disable=args.no_progress)
    steps = 0
    for data in collector:
        for key in ("done", "terminated"):
            flag = data.get(("next", key)).unsqueeze(-2).expand(*data.batch_size, n, 1)
            data.set(("next", "agents", key), flag)
        with torch.no_grad():
            loss.value_estimator(data, params=loss.critic_network_params,
                                 target_params=loss.target_critic_network_params)
        flat = data.reshape(-1)
        for _ in range(args.epochs):
            perm = torch.randperm(flat.shape[0])
            for start in range(0, flat.shape[0], args.minibatch):
                out = loss(flat[perm[start:start + args.minibatch]])
                total = out["loss_objective"] + out["loss_critic"]
                optim.zero_grad()
                total.backward()
                torch.nn.utils.clip_grad_norm_(loss.parameters(), args.max_grad_norm)
                optim.step()
        collector.update_policy_weights_()
        steps += frames * n
        recent = env.episode_rewards[-50:]
        bar.update(frames * n)
        bar.set_postfix(ep_r=f"{np.mean(recent):.1f}" if recent else "-",
                        r=f"{data.get(('next', *REWARD)).mean().item():.3f}")
    bar.close()
    collector.shutdown()
    wall = time.perf_counter() - t0
    config = {
        "algo": "mappo", "argv": sys.argv, "args": {k: str(v) if isinstance(v, Path) else v
                                                     for k, v in vars(args).items()},
        "mode": "shared", "obs_transform": OBS_TRANSFORM, "neighbour_slots": 4,
        "n_robots": n, "train_reward": "bounded", "backend": "ideal",
        "agent_steps": steps, "team_steps": steps // n, "wall_time_s": round(wall, 1),
        "versions": {"python": platform.python_version(), "torch": torch.__version__,
                     "torchrl": torchrl.__version__, "tensordict": tensordict.__version__},
    }
    out = Path(args.out)
    export_mappo_actor(mlp, out, layout, extra={
        "command": " ".join(["python -m baselines.mappo", *sys.argv[1:]]),
        "agent_steps": steps, "wall_time_s": round(wall, 1)})
    (out / "config.json").write_text(json.dumps(config, indent=1) + "\n")
    return config


def main(argv=None) -> int:
    """CLI entry point."""
    args = build_parser().parse_args(argv)
    torch.set_num_threads(1)
    config = train(args)
    print(f"wrote {args.out} ({config['agent_steps']} agent steps, {config['wall_time_s']} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
