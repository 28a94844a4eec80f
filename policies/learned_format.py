"""The data-only policy checkpoint: weights as tensors, everything else as JSON.

A checkpoint is a folder (or the two files) ``policy.pt`` + ``policy.json``:

* ``policy.pt``: a flat ``{name: tensor}`` dict written with ``torch.save`` and read back with
  ``torch.load(weights_only=True)``, which refuses any pickled object other than tensors and
  plain containers, so loading it cannot run code. Names: ``hidden.<i>.weight`` /
  ``hidden.<i>.bias`` for the hidden layers, ``head.weight`` / ``head.bias`` for the action
  mean.
* ``policy.json``: the format tag and version, the algorithm, the actor's architecture (hidden
  sizes, activation, output squashing), the observation statistics (VecNormalize's mean, var,
  clip and epsilon, or null), the observation transform and the per-agent observation layout
  the policy was trained on (``k``, ``H``, ``K``, ``neighbour_slots``, ``size``). Spaces are
  rebuilt from the env, never unpickled.

The actor is the deterministic part of an SB3 policy: PPO's ``mlp_extractor.policy_net`` +
``action_net`` with the mean clipped to [-1, 1] (``head="clip"``), SAC's ``latent_pi`` + ``mu``
squashed by tanh (``head="tanh"``); any other MLP actor (e.g. the TorchRL MAPPO actor of
``baselines.mappo``) is written with :func:`export_mlp_actor`. Inference here is plain numpy.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

__all__ = [
    "FORMAT",
    "VERSION",
    "DataPolicy",
    "export_mlp_actor",
    "export_sb3_actor",
    "is_data_checkpoint",
    "load_data_policy",
]

FORMAT = "nmm_envs-policy"
VERSION = 1
ACTIVATIONS = {"tanh": np.tanh, "relu": lambda x: np.maximum(x, 0.0)}
HEADS = ("clip", "tanh")


def _files(path) -> tuple[Path, Path]:
    p = Path(path)
    if p.is_dir():
        return p / "policy.pt", p / "policy.json"
    if p.suffix in (".pt", ".json"):
        return p.with_suffix(".pt"), p.with_suffix(".json")
    return p / "policy.pt", p / "policy.json"


def is_data_checkpoint(path) -> bool:
    """Whether ``path`` (a folder, ``policy.pt`` or ``policy.json``) names a data checkpoint."""
    pt, js = _files(path)
    return pt.is_file() and js.is_file()


class DataPolicy:
    """A deterministic MLP actor with its observation statistics (numpy inference).

    Parameters
    ----------
    layers : list of (ndarray, ndarray)
        ``(weight (out, in), bias (out,))`` per hidden layer, then the head's.
    meta : dict
        The ``policy.json`` content.
    """

    def __init__(self, layers, meta: dict):
        self.layers = [(np.asarray(w, np.float32), np.asarray(b, np.float32)) for w, b in layers]
        self.meta = meta
        self.activation = ACTIVATIONS[meta["activation"]]
        self.head = meta["head"]
        norm = meta.get("obs_norm")
        if norm is None:
            self.mean = self.std = None
        else:
            self.mean = np.asarray(norm["mean"], np.float64)
            self.std = np.sqrt(np.asarray(norm["var"], np.float64) + float(norm["epsilon"]))
            self.clip = float(norm["clip_obs"])
        self.obs_size = int(meta["obs_size"])
        self.act_size = int(meta["act_size"])

    def normalise(self, obs: np.ndarray) -> np.ndarray:
        """VecNormalize's observation normalisation (identity without statistics)."""
        if self.mean is None:
            return np.asarray(obs, np.float32)
        return np.clip((obs - self.mean) / self.std, -self.clip, self.clip).astype(np.float32)

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        """Actions (..., act_size) in [-1, 1] from raw (transformed) observations (..., size)."""
        x = self.normalise(np.asarray(obs, np.float64))
        for w, b in self.layers[:-1]:
            x = self.activation(x @ w.T + b)
        w, b = self.layers[-1]
        y = x @ w.T + b
        y = np.tanh(y) if self.head == "tanh" else np.clip(y, -1.0, 1.0)
        return y.astype(np.float64)


def _linears(seq) -> list:
    import torch

    return [m for m in seq.modules() if isinstance(m, torch.nn.Linear)]


def export_sb3_actor(model, out, layout, obs_transform: str = "none", vec_normalize=None,
                     extra: dict | None = None) -> tuple[Path, Path]:
    """Write the deterministic actor of an SB3 PPO/SAC model as a data-only checkpoint.

    Parameters
    ----------
    model : stable_baselines3 PPO or SAC
        With an MLP policy (SB3's ``MlpPolicy``).
    out : str or Path
        Folder to write ``policy.pt`` and ``policy.json`` into (created).
    layout : ObservationLayout
        The per-agent layout the model was trained on.
    obs_transform : str
        The feature transform of training (``policies.learned.transform_observation``).
    vec_normalize : VecNormalize, optional
        Its observation statistics are stored (as JSON numbers).
    extra : dict, optional
        More JSON-able metadata (training command, budget, ...), stored under ``"training"``.

    Returns
    -------
    (Path, Path)
        The two files.
    """
    import torch

    name = type(model).__name__.lower()
    pol = model.policy
    if name == "ppo":
        hidden, head = _linears(pol.mlp_extractor.policy_net), pol.action_net
        act = pol.activation_fn
        squash = "clip"
    elif name == "sac":
        hidden, head = _linears(pol.actor.latent_pi), pol.actor.mu
        act = pol.actor.latent_pi[1].__class__ if len(pol.actor.latent_pi) > 1 else torch.nn.ReLU
        squash = "tanh"
    else:
        raise ValueError(f"cannot export {type(model).__name__}: PPO or SAC only")
    act_name = {torch.nn.Tanh: "tanh", torch.nn.ReLU: "relu"}.get(act)
    if act_name is None:
        raise ValueError(f"activation {act} is not supported (tanh, relu)")
    norm = None
    if vec_normalize is not None and getattr(vec_normalize, "norm_obs", False):
        rms = vec_normalize.obs_rms
        norm = {"mean": np.asarray(rms.mean, float).tolist(),
                "var": np.asarray(rms.var, float).tolist(),
                "clip_obs": float(vec_normalize.clip_obs),
                "epsilon": float(vec_normalize.epsilon)}
    layers = [(lin.weight.detach().cpu(), lin.bias.detach().cpu()) for lin in [*hidden, head]]
    return export_mlp_actor(layers, out, layout, name, act_name, squash, obs_transform, extra,
                            obs_norm=norm)


def export_mlp_actor(layers, out, layout, algo: str, activation: str, head: str,
                     obs_transform: str = "none", extra: dict | None = None,
                     obs_norm: dict | None = None) -> tuple[Path, Path]:
    """Write a deterministic MLP actor given as weight matrices as a data-only checkpoint.

    Parameters
    ----------
    layers : list of (tensor or ndarray, tensor or ndarray)
        ``(weight (out, in), bias (out,))`` of every hidden layer, then of the head (the
        action mean before the head's squashing).
    out : str or Path
        Folder to write ``policy.pt`` and ``policy.json`` into (created).
    layout : ObservationLayout
        The per-agent layout the actor was trained on.
    algo : str
        The training algorithm, stored as ``meta["algo"]`` (e.g. ``"mappo"``).
    activation : str
        Hidden activation, one of ``"tanh"``, ``"relu"``.
    head : str
        ``"tanh"`` or ``"clip"``.
    obs_transform : str
        The feature transform of training.
    extra : dict, optional
        JSON-able training metadata, stored under ``"training"``.
    obs_norm : dict, optional
        Observation statistics ``{"mean", "var", "clip_obs", "epsilon"}`` (JSON numbers);
        None: the actor reads raw (transformed) observations.

    Returns
    -------
    (Path, Path)
        The two files.
    """
    import torch

    if activation not in ACTIVATIONS or head not in HEADS:
        raise ValueError(f"unknown activation {activation!r} or head {head!r}")
    tensors = {}
    ws = [torch.as_tensor(np.asarray(w, np.float32)) for w, _ in layers]
    bs = [torch.as_tensor(np.asarray(b, np.float32)) for _, b in layers]
    for i, (w, b) in enumerate(zip(ws[:-1], bs[:-1], strict=True)):
        tensors[f"hidden.{i}.weight"], tensors[f"hidden.{i}.bias"] = w.clone(), b.clone()
    tensors["head.weight"], tensors["head.bias"] = ws[-1].clone(), bs[-1].clone()
    meta = {
        "format": FORMAT,
        "version": VERSION,
        "algo": algo,
        "hidden": [int(w.shape[0]) for w in ws[:-1]],
        "activation": activation,
        "head": head,
        "obs_size": int(ws[0].shape[1]),
        "act_size": int(ws[-1].shape[0]),
        "obs_transform": obs_transform,
        "obs_norm": obs_norm,
        "layout": {"k": layout.k, "H": layout.H, "K": layout.K,
                   "neighbour_slots": layout.neighbour_slots, "n": layout.n,
                   "size": layout.size},
        "training": extra or {},
    }
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    pt, js = out / "policy.pt", out / "policy.json"
    torch.save(tensors, pt)
    js.write_text(json.dumps(meta, indent=1) + "\n")
    return pt, js


def load_data_policy(path) -> DataPolicy:
    """Load a data-only checkpoint (see the module docstring); never unpickles objects.

    Raises
    ------
    FileNotFoundError
        ``policy.pt`` or ``policy.json`` missing.
    ValueError
        A file that is not a data checkpoint of this format: a pickle carrying objects other
        than tensors (refused by ``torch.load(weights_only=True)``), missing or misshapen
        weights, a JSON without the format tag, an unknown activation or head.
    """
    import pickle

    import torch

    pt, js = _files(path)
    for f in (pt, js):
        if not f.is_file():
            raise FileNotFoundError(f"no data-only policy file at {f}")
    try:
        meta = json.loads(js.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise ValueError(f"unreadable policy metadata {js}: {exc}") from exc
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise ValueError(f"{js} is not an {FORMAT} file (format tag missing)")
    if meta.get("version") != VERSION:
        raise ValueError(f"{js} has format version {meta.get('version')}, this reads {VERSION}")
    if meta.get("activation") not in ACTIVATIONS or meta.get("head") not in HEADS:
        raise ValueError(f"{js}: unknown activation {meta.get('activation')!r} or head "
                         f"{meta.get('head')!r}")
    try:
        tensors = torch.load(pt, map_location="cpu", weights_only=True)
    except (pickle.UnpicklingError, RuntimeError, EOFError, OSError, ValueError) as exc:
        raise ValueError(
            f"refusing {pt}: it is not a weights-only tensor file ({type(exc).__name__}: "
            f"{str(exc).splitlines()[0] if str(exc) else ''}); data checkpoints never unpickle "
            "objects"
        ) from exc
    if not isinstance(tensors, dict) or not all(
        isinstance(k, str) and isinstance(v, torch.Tensor) for k, v in tensors.items()
    ):
        raise ValueError(f"{pt} must hold a dict of named tensors")
    layers = []
    names = [f"hidden.{i}" for i in range(len(meta.get("hidden", [])))] + ["head"]
    width = int(meta["obs_size"])
    for nm in names:
        try:
            w = tensors[f"{nm}.weight"].numpy()
            b = tensors[f"{nm}.bias"].numpy()
        except KeyError as exc:
            raise ValueError(f"{pt} lacks the tensor {exc.args[0]!r}") from None
        if w.ndim != 2 or w.shape[1] != width or b.shape != (w.shape[0],):
            raise ValueError(f"{pt}: {nm} has shapes {w.shape}/{b.shape}, expected (*, {width})")
        layers.append((w, b))
        width = w.shape[0]
    if width != int(meta["act_size"]):
        raise ValueError(f"{pt}: head gives {width} outputs, metadata says {meta['act_size']}")
    norm = meta.get("obs_norm")
    if norm is not None and len(norm.get("mean", ())) != int(meta["obs_size"]):
        raise ValueError(f"{js}: observation statistics do not match obs_size")
    return DataPolicy(layers, meta)
