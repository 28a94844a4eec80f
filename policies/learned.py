"""A trained policy (PPO or SAC, stable-baselines3) behind the shared :class:`Policy` interface.

Default: a **data-only checkpoint** (:mod:`policies.learned_format`): a folder holding
``policy.pt`` (tensors only, read with ``torch.load(weights_only=True)``, which refuses any
other pickled object, so a crafted file cannot run code) and ``policy.json`` (architecture,
observation statistics, observation transform and layout). ``python -m baselines.train``
writes one into its output folder (and ``best/`` with ``--eval-every``). Inference is numpy;
stable-baselines3 is not needed.

A policy trained with ``neighbour_slots=M`` (the K nearest graph neighbours, the layout that
does not depend on the team size) acts in an env of any team size and any neighbour layout:
the env's neighbour rows are re-sorted nearest first (EE distance, ties by index) into M
slots, exactly what the env itself serves with ``neighbour_slots=M``
(:func:`to_neighbour_slots`). A policy trained on the full layout (one row per other robot)
needs the same team size.

Opt-in, unsafe: an SB3 ``.zip`` (a training folder's ``model.zip`` or a checkpoint under
``checkpoints/``) unpickles Python objects with cloudpickle on load, so a crafted file runs
code. It is refused unless ``allow_pickle=True`` (the leaderboard's ``sb3-unsafe:PATH``), and
then loaded with a warning. Its ``config.json`` (next to it or one level up) says the algorithm
and the mode (``shared``: per-agent observation -> 4 actions; ``central``: joint observation
``n * size`` -> ``4 n``), ``<model>.obs_norm.npz`` its observation statistics.

Errors: a missing file raises ``FileNotFoundError`` naming the path; an SB3 zip without
``allow_pickle``, a file that is not a loadable checkpoint, or a checkpoint whose spaces do not
fit the env (another observation layout, another team size for a full-layout model) raise
``ValueError`` saying why.
"""

from __future__ import annotations

import json
import warnings
from pathlib import Path

import numpy as np

from .base import Policy
from .learned_format import is_data_checkpoint, load_data_policy

__all__ = [
    "OBS_TRANSFORMS",
    "TRACKING_FIELDS",
    "TRACKING_SCALES",
    "LearnedPolicy",
    "UnsafeCheckpointError",
    "to_neighbour_slots",
    "load_config",
    "obs_norm_path",
    "save_obs_norm",
    "transform_observation",
]

OBS_TRANSFORMS = ("none", "relative", "tracking", "tracking_scaled")

TRACKING_FIELDS = (
    "ee_vel",
    "base_vel",
    "ee_ref_pos",
    "ee_ref_vel",
    "ee_ref_acc",
    "base_ref_pos",
    "base_ref_vel",
    "base_ref_acc",
)
"""The fields the ``"tracking"`` transform keeps (the rest is zeroed)."""

TRACKING_SCALES = {
    "ee_vel": 0.5, "base_vel": 0.5,
    "ee_ref_pos": 0.1, "base_ref_pos": 0.1,
    "ee_ref_vel": 0.5, "base_ref_vel": 0.5,
    "ee_ref_acc": 0.5, "base_ref_acc": 0.5,
}
"""Fixed physical scale of each :data:`TRACKING_FIELDS` field for ``"tracking_scaled"``
(m for positions, m/s for velocities, m/s^2 for accelerations): the feature is the field
divided by it, so a 1 cm error reads 0.1 and a 0.5 m/s^2 reference acceleration 1."""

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

    ``"tracking"`` keeps only the own velocities and the references relative to the own
    positions (:data:`TRACKING_FIELDS`: reference-minus-own positions, reference velocities and
    accelerations, now and previewed) and zeroes everything else (absolute positions, heading,
    arm angles, path parameters, formation scale, neighbours, obstacles, object, grasp). Those
    are what a tracking law needs, and the same in every scenario family and team size; the
    rest differs between the start of an episode and its later phases (turns, the formation's
    transform near obstacles, the stop at the end) and between the ideal and PyBullet
    backends, and a policy trained on short episodes extrapolates badly on it.

    ``"tracking_scaled"`` is ``"tracking"`` with every kept field divided by a fixed physical
    scale (:data:`TRACKING_SCALES`), meant to be trained *without* running observation
    statistics: running statistics fitted on mostly straight paths give a turn's reference
    acceleration 10-30 standard deviations, which VecNormalize clips, so the feedforward a
    turn needs was lost (measured on the first shipped checkpoint).
    """
    if kind == "none":
        return obs
    if kind in ("tracking", "tracking_scaled"):
        out = np.zeros_like(obs, dtype=np.float32)
        for name in TRACKING_FIELDS:
            scale = TRACKING_SCALES[name] if kind == "tracking_scaled" else 1.0
            out[..., layout.slices[name]] = obs[..., layout.slices[name]] / scale
        return out
    if kind != "relative":
        raise ValueError(f"unknown observation transform {kind!r}; choose one of {OBS_TRANSFORMS}")
    out = np.array(obs, dtype=np.float32, copy=True)
    sl = layout.slices
    own_sigma = out[..., sl["sigma"]].copy()  # (..., 2)
    for name in ("ee_pos", "base_pos", "sigma", "time_left"):
        out[..., sl[name]] = 0.0
    rows = getattr(layout, "neighbour_rows", layout.n - 1)
    if layout.n > 1 and rows:
        lead = out.shape[:-1]
        nb = out[..., sl["neighbours"]].reshape(*lead, rows, -1)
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


class UnsafeCheckpointError(ValueError):
    """An SB3 ``.zip`` (pickled objects) asked for without ``allow_pickle=True``."""


def _resolve_model_path(path) -> Path:
    """A data checkpoint's folder (or its ``policy.json``), else the SB3 zip's path."""
    p = Path(path)
    if is_data_checkpoint(p):
        return p if p.is_dir() else p.parent
    if p.is_dir():
        p = p / "model.zip"
    if not p.exists() and p.suffix != ".zip" and p.with_suffix(".zip").exists():
        p = p.with_suffix(".zip")  # SB3's own convention: save("x") writes x.zip
    if not p.is_file():
        if p.name in ("policy.pt", "policy.json") or (p.parent / "policy.json").exists():
            raise FileNotFoundError(f"incomplete data checkpoint at {p.parent}: need policy.pt "
                                    "and policy.json")
        raise FileNotFoundError(f"no saved model at {p}")
    return p


def to_neighbour_slots(obs: np.ndarray, layout, slots: int) -> np.ndarray:
    """Observations (..., layout.size) re-laid into ``slots`` nearest-neighbour rows.

    The result is what the env serves with ``neighbour_slots=slots``: the graph neighbours
    (mask 1) nearest first by EE distance (ties by index, as the env orders them), masked
    zero rows after them; every other field is copied by name.

    Parameters
    ----------
    obs : ndarray (..., layout.size)
    layout : ObservationLayout
        The layout of ``obs`` (full or already slotted).
    slots : int
        M of the target layout.

    Returns
    -------
    ndarray (..., target.size), float32
    """
    from nmm_envs.envs.observation import ObservationLayout

    target = ObservationLayout(layout.n, layout.k, layout.H, layout.K, neighbour_slots=slots)
    obs = np.asarray(obs, np.float32)
    lead = obs.shape[:-1]
    out = np.zeros(lead + (target.size,), np.float32)
    for name, _ in layout.fields:
        if name != "neighbours":
            out[..., target.slices[name]] = obs[..., layout.slices[name]]
    rows = layout.neighbour_rows
    if rows and layout.n > 1:
        nb = obs[..., layout.slices["neighbours"]].reshape(lead + (rows, -1))
        live = nb[..., 0] > 0.5
        dist = np.where(live, np.hypot(nb[..., 1], nb[..., 2]), np.inf)
        order = np.argsort(dist, axis=-1, kind="stable")[..., :slots]
        picked = np.take_along_axis(nb, order[..., None], axis=-2)
        picked *= np.take_along_axis(live, order, axis=-1)[..., None]
        full = np.zeros(lead + (slots, nb.shape[-1]), np.float32)
        full[..., : picked.shape[-2], :] = picked
        out[..., target.slices["neighbours"]] = full.reshape(lead + (-1,))
    return out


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
    """A trained policy acting for the team (see the module docstring).

    Parameters
    ----------
    scenario, layout, action_format
        See :class:`~policies.base.Policy`.
    path : str or Path
        A data checkpoint (folder with ``policy.pt`` + ``policy.json``, or one of the two
        files); with ``allow_pickle=True`` also an SB3 ``.zip`` or a folder holding
        ``model.zip``.
    deterministic : bool
        SB3 zips only: act with the mean action (default) rather than sampling. Data
        checkpoints hold the deterministic actor only.
    device : str
        SB3 zips only: torch device for inference (default ``"cpu"``).
    allow_pickle : bool
        Allow loading an SB3 ``.zip`` (unpickles objects: runs any code a crafted file
        carries). Default False: such a file is refused with :class:`UnsafeCheckpointError`.

    Attributes
    ----------
    kind : str
        ``"data"`` or ``"sb3-zip"``.
    algo, mode : str
        ``"ppo"`` / ``"sac"`` (data checkpoints also ``"mappo"``, :mod:`baselines.mappo`) and
        ``"shared"`` / ``"central"`` (data checkpoints: shared).
    meta : dict or None
        The ``policy.json`` content (data checkpoints).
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
        allow_pickle: bool = False,
    ):
        super().__init__(scenario, layout, action_format)
        if path is None:
            raise ValueError("LearnedPolicy needs path= (a checkpoint folder or its files)")
        self.path = _resolve_model_path(path)
        self.deterministic = bool(deterministic)
        self.meta = None
        if self.path.is_dir():
            self._init_data()
        elif not allow_pickle:
            raise UnsafeCheckpointError(
                f"{self.path} is a stable-baselines3 zip: loading it unpickles Python objects, "
                "which runs any code a crafted file carries. Load a data-only checkpoint "
                "(policy.pt + policy.json, written by baselines.train) instead, or, for a file "
                "you trust, pass allow_pickle=True (leaderboard: sb3-unsafe:PATH)"
            )
        else:
            warnings.warn(
                f"loading {self.path} with pickle (allow_pickle=True): it can run arbitrary "
                "code; only load files you trust",
                stacklevel=2,
            )
            self._init_zip(device)

    # -- data-only checkpoints ----------------------------------------------------------------
    def _init_data(self) -> None:
        self.kind = "data"
        self.net = load_data_policy(self.path)
        self.meta = meta = self.net.meta
        self.config = load_config(self.path / "policy.json")
        self.algo, self.mode = meta["algo"], "shared"
        self.obs_transform = meta.get("obs_transform", "none")
        if self.obs_transform not in OBS_TRANSFORMS:
            raise ValueError(f"{self.path} names unknown obs_transform {self.obs_transform!r}")
        want, env = meta["layout"], self.layout
        self.slots = want.get("neighbour_slots")
        same = (want["k"], want["H"], want["K"]) == (env.k, env.H, env.K)
        if self.slots is None:
            same = same and want["n"] == env.n and want["size"] == env.size
        if not same or self.net.obs_size != want["size"] or self.net.act_size != 4:
            raise ValueError(
                f"checkpoint {self.path} does not fit this env: trained on layout {want} "
                f"(observation {self.net.obs_size}, action {self.net.act_size}); the env has "
                f"{env.n} robots, k={env.k}, H={env.H}, K={env.K}, observation {env.size}"
                + ("" if self.slots is not None else
                   " (a full-layout model needs the same team size; train with "
                   "--neighbour-slots for any team size)")
            )
        self.name = f"{self.algo}-shared"

    # -- SB3 zips (opt-in) ---------------------------------------------------------------------
    def _init_zip(self, device: str) -> None:
        sb3 = _sb3()
        self.kind = "sb3-zip"
        self.slots = None
        self.config = load_config(self.path)
        algo = (self.config or {}).get("algo")
        if algo is not None and algo not in ("ppo", "sac"):
            raise ValueError(f"config of {self.path} names unknown algo {algo!r}")
        errors = []
        self.model = None
        for name in [algo] if algo else ["ppo", "sac"]:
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
        with np.load(path, allow_pickle=False) as data:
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
        allow_pickle: bool = False,
    ) -> LearnedPolicy:
        """Load a checkpoint for ``scenario`` / ``layout`` (see the class parameters)."""
        return cls(scenario, layout, action_format, path=path, deterministic=deterministic,
                   device=device, allow_pickle=allow_pickle)

    def _normalise(self, obs: np.ndarray) -> np.ndarray:
        if self._norm is None:
            return obs.astype(np.float32)
        n = self._norm
        out = (obs - n["mean"]) / np.sqrt(n["var"] + n["epsilon"])
        return np.clip(out, -n["clip_obs"], n["clip_obs"]).astype(np.float32)

    def _features(self, obs: np.ndarray) -> np.ndarray:
        """Env observations (..., size) -> what the network was trained on."""
        obs = transform_observation(obs, self.layout, self.obs_transform)
        if self.kind == "data" and self.slots is not None:
            if self.layout.neighbour_slots != self.slots or self.layout.size != self.net.obs_size:
                obs = to_neighbour_slots(obs, self.layout, self.slots)
        return obs

    def act_array(self, obs: np.ndarray) -> np.ndarray:
        """Actions (n, 4) in [-1, 1] from the team's observations (n, layout.size)."""
        obs = np.asarray(obs, dtype=np.float64)
        n = self.layout.n
        if obs.shape != (n, self.layout.size):
            raise ValueError(f"expected observations ({n}, {self.layout.size}), got {obs.shape}")
        return self.act_batch(obs[None])[0]

    def act_batch(self, obs: np.ndarray) -> np.ndarray:
        """Actions (B, n, 4) from a batch of teams' observations (B, n, layout.size), at once."""
        obs = np.asarray(obs, dtype=np.float64)
        n = self.layout.n
        if obs.ndim != 3 or obs.shape[1:] != (n, self.layout.size):
            raise ValueError(f"act_batch takes observations (B, {n}, {self.layout.size}), "
                             f"got {obs.shape}")
        B = obs.shape[0]
        x = self._features(obs)
        if self.kind == "data":
            return self.net(x.reshape(B * n, -1)).reshape(B, n, 4)
        if self.mode == "shared":
            action, _ = self.model.predict(self._normalise(x.reshape(B * n, -1)),
                                           deterministic=self.deterministic)
            return np.asarray(action, dtype=np.float64).reshape(B, n, 4)
        joint = self._normalise(x.reshape(B, -1))
        action, _ = self.model.predict(joint, deterministic=self.deterministic)
        return np.asarray(action, dtype=np.float64).reshape(B, n, 4)

    def predict(self, observation, state=None, episode_start=None, deterministic: bool = True):
        """SB3's signature on per-agent batches (see :meth:`Policy.predict`); honours
        ``deterministic`` for this call."""
        saved, self.deterministic = self.deterministic, bool(deterministic)
        try:
            return super().predict(observation, state, episode_start, deterministic)
        finally:
            self.deterministic = saved
