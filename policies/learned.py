"""A saved stable-baselines3 model (PPO or SAC) behind the shared :class:`Policy` interface.

The model comes from ``python -m baselines.train`` (see :mod:`baselines.train`): a directory
with ``model.zip`` and ``config.json``, or any ``.zip`` of it (a checkpoint under
``checkpoints/``; its ``config.json`` is looked up next to it and one level up). The config says
the algorithm and the mode:

* ``shared`` (parameter sharing): the model maps one agent's observation (``layout.size``) to
  its action (4); :meth:`LearnedPolicy.act_array` feeds the team's ``(n, size)`` batch at once;
* ``central``: the model maps the joint observation (``n * size``) to the joint action
  (``4 n``); the team's observations are concatenated in agent order.

Without a config the algorithm is found by trying PPO then SAC, and the mode from the model's
observation size. A model trained with ``--obs-transform relative`` gets the same feature
transform (:func:`transform_observation`) here. Models trained with ``--normalize`` carry
their observation statistics in ``<model>.obs_norm.npz``, applied here exactly as SB3's
``VecNormalize`` does.

Errors: a missing file raises ``FileNotFoundError`` naming the path; a file that is not a
loadable SB3 model raises ``ValueError``; a model whose observation or action space does not
fit the env (another team size, another layout) raises ``ValueError`` saying both shapes.
stable-baselines3 is imported lazily, so the rest of :mod:`policies` works without it.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from .base import Policy

__all__ = [
    "OBS_TRANSFORMS",
    "LearnedPolicy",
    "load_config",
    "obs_norm_path",
    "save_obs_norm",
    "transform_observation",
]

OBS_TRANSFORMS = ("none", "relative")

_INSTALL_HINT = 'learned policies need stable-baselines3: pip install "nmm_envs[rl]"'


def obs_norm_path(model_path) -> Path:
    """Where the observation statistics of ``model_path`` (a ``.zip``) live."""
    p = Path(model_path)
    return p.parent / (p.name.removesuffix(".zip") + ".obs_norm.npz")


def transform_observation(obs: np.ndarray, layout, kind: str = "none") -> np.ndarray:
    """The feature transform a model was trained with, on per-agent observations (..., size).

    ``"none"`` returns the observation unchanged. ``"relative"`` removes what grows along the
    path, so that a policy trained on short episodes sees the same features all along a long
    one: the absolute EE and base positions, the own path parameters and ``time_left`` are
    zeroed, and the neighbours' path parameters become their differences to the own ones
    (masked slots stay zero). Everything else is already relative (references minus position,
    neighbours minus own, obstacles, object) and passes through.
    """
    if kind == "none":
        return obs
    if kind != "relative":
        raise ValueError(f"unknown observation transform {kind!r}; choose one of {OBS_TRANSFORMS}")
    out = np.array(obs, dtype=np.float32, copy=True)
    sl = layout.slices
    own_sigma = out[..., sl["sigma"]].copy()  # (..., 2)
    for name in ("ee_pos", "base_pos", "sigma", "time_left"):
        out[..., sl[name]] = 0.0
    if layout.n > 1:
        lead = out.shape[:-1]
        nb = out[..., sl["neighbours"]].reshape(*lead, layout.n - 1, -1)
        nb[..., 9:11] = (nb[..., 9:11] - own_sigma[..., None, :]) * nb[..., :1]
        out[..., sl["neighbours"]] = nb.reshape(*lead, -1)
    return out


def save_obs_norm(model_path, vec_normalize) -> Path:
    """Write a ``VecNormalize``'s observation statistics next to ``model_path``."""
    path = obs_norm_path(model_path)
    rms = vec_normalize.obs_rms
    np.savez(
        path,
        mean=np.asarray(rms.mean, np.float64),
        var=np.asarray(rms.var, np.float64),
        clip_obs=float(vec_normalize.clip_obs),
        epsilon=float(vec_normalize.epsilon),
    )
    return path


def _resolve_model_path(path) -> Path:
    p = Path(path)
    if p.is_dir():
        p = p / "model.zip"
    if not p.exists() and p.suffix != ".zip" and p.with_suffix(".zip").exists():
        p = p.with_suffix(".zip")  # SB3's own convention: save("x") writes x.zip
    if not p.is_file():
        raise FileNotFoundError(f"no saved model at {p}")
    return p


def load_config(model_path) -> dict | None:
    """The ``config.json`` of a model (next to it, or one directory up), or None."""
    p = Path(model_path)
    for candidate in (p.parent / "config.json", p.parent.parent / "config.json"):
        if candidate.is_file():
            try:
                return json.loads(candidate.read_text())
            except (OSError, json.JSONDecodeError) as exc:
                raise ValueError(f"unreadable config {candidate}: {exc}") from exc
    return None


def _sb3():
    try:
        import stable_baselines3
    except ImportError as exc:
        raise ImportError(_INSTALL_HINT) from exc
    return stable_baselines3


class LearnedPolicy(Policy):
    """A trained SB3 model acting for the team.

    Parameters
    ----------
    scenario, layout, action_format
        See :class:`~policies.base.Policy`.
    path : str or Path
        The training output directory, or a model ``.zip`` (final model or checkpoint).
    deterministic : bool
        Act with the mean action (default) rather than sampling.
    device : str
        torch device for inference (default ``"cpu"``).

    Attributes
    ----------
    model : stable_baselines3 BaseAlgorithm
        The loaded model.
    algo, mode : str
        ``"ppo"`` / ``"sac"`` and ``"shared"`` / ``"central"``.
    config : dict or None
        The training config (``config.json``), when found.
    """

    name = "learned"

    def __init__(
        self,
        scenario,
        layout,
        action_format: str = "dict",
        path=None,
        deterministic: bool = True,
        device: str = "cpu",
    ):
        super().__init__(scenario, layout, action_format)
        if path is None:
            raise ValueError("LearnedPolicy needs path= (a training output dir or a model .zip)")
        sb3 = _sb3()
        self.path = _resolve_model_path(path)
        self.config = load_config(self.path)
        self.deterministic = bool(deterministic)
        algo = (self.config or {}).get("algo")
        if algo is not None and algo not in ("ppo", "sac"):
            raise ValueError(f"config of {self.path} names unknown algo {algo!r}")
        candidates = [algo] if algo else ["ppo", "sac"]
        errors = []
        self.model = None
        for name in candidates:
            cls = {"ppo": sb3.PPO, "sac": sb3.SAC}[name]
            try:
                self.model = cls.load(self.path, device=device)
                self.algo = name
                break
            except Exception as exc:  # noqa: BLE001 - SB3 raises many kinds on a bad zip
                errors.append(f"{name.upper()}: {type(exc).__name__}: {exc}")
        if self.model is None:
            raise ValueError(
                f"cannot load {self.path} as a stable-baselines3 model ({'; '.join(errors)})"
            )
        self.mode = self._check_spaces()
        self.obs_transform = (self.config or {}).get("obs_transform", "none")
        if self.obs_transform not in OBS_TRANSFORMS:
            raise ValueError(
                f"config of {self.path} names unknown obs_transform {self.obs_transform!r}"
            )
        self.name = f"{self.algo}-{self.mode}"
        self._norm = self._load_norm()

    def _check_spaces(self) -> str:
        n, size = self.layout.n, self.layout.size
        obs_shape = tuple(getattr(self.model.observation_space, "shape", None) or ())
        act_shape = tuple(getattr(self.model.action_space, "shape", None) or ())
        mode = (self.config or {}).get("mode")
        if mode is None:
            mode = "central" if obs_shape == (n * size,) and n > 1 else "shared"
        if mode not in ("shared", "central"):
            raise ValueError(f"config of {self.path} names unknown mode {mode!r}")
        want_obs, want_act = ((size,), (4,)) if mode == "shared" else ((n * size,), (4 * n,))
        if obs_shape != want_obs or act_shape != want_act:
            trained = ""
            if self.config:
                trained = (
                    f" (trained on {self.config.get('scenario_name', '?')}, "
                    f"{self.config.get('n_robots', '?')} robots)"
                )
            raise ValueError(
                f"model {self.path}{trained} does not fit this env: its {mode}-mode spaces are "
                f"observation {obs_shape} / action {act_shape}, the env needs {want_obs} / "
                f"{want_act} ({n} robots, {size} observation entries per agent)"
            )
        return mode

    def _load_norm(self):
        path = obs_norm_path(self.path)
        wanted = bool((self.config or {}).get("normalize", False))
        if not path.is_file():
            if wanted:
                raise FileNotFoundError(
                    f"{self.path} was trained with --normalize but {path} is missing"
                )
            return None
        with np.load(path) as data:
            norm = {k: data[k] for k in ("mean", "var", "clip_obs", "epsilon")}
        if norm["mean"].shape != self.model.observation_space.shape:
            raise ValueError(
                f"{path} holds statistics of shape {norm['mean'].shape}, the model observes "
                f"{self.model.observation_space.shape}"
            )
        return norm

    @classmethod
    def load(
        cls,
        path,
        scenario,
        layout,
        action_format: str = "dict",
        deterministic: bool = True,
        device: str = "cpu",
    ) -> LearnedPolicy:
        """Load a saved model for ``scenario`` / ``layout`` (see the class parameters)."""
        return cls(
            scenario, layout, action_format, path=path, deterministic=deterministic, device=device
        )

    def _normalise(self, obs: np.ndarray) -> np.ndarray:
        if self._norm is None:
            return obs.astype(np.float32)
        n = self._norm
        out = (obs - n["mean"]) / np.sqrt(n["var"] + n["epsilon"])
        return np.clip(out, -n["clip_obs"], n["clip_obs"]).astype(np.float32)

    def act_array(self, obs: np.ndarray) -> np.ndarray:
        """Actions (n, 4) in [-1, 1] from the team's observations (n, layout.size)."""
        obs = np.asarray(obs, dtype=np.float64)
        n = self.layout.n
        if obs.shape != (n, self.layout.size):
            raise ValueError(f"expected observations ({n}, {self.layout.size}), got {obs.shape}")
        obs = transform_observation(obs, self.layout, self.obs_transform)
        if self.mode == "shared":
            action, _ = self.model.predict(self._normalise(obs), deterministic=self.deterministic)
            return np.asarray(action, dtype=np.float64).reshape(n, 4)
        joint = self._normalise(obs.reshape(1, -1))
        action, _ = self.model.predict(joint, deterministic=self.deterministic)
        return np.asarray(action, dtype=np.float64).reshape(n, 4)

    def predict(self, observation, state=None, episode_start=None, deterministic: bool = True):
        """SB3's signature on per-agent batches (see :meth:`Policy.predict`); honours
        ``deterministic`` for this call."""
        saved, self.deterministic = self.deterministic, bool(deterministic)
        try:
            return super().predict(observation, state, episode_start, deterministic)
        finally:
            self.deterministic = saved
