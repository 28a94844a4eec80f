"""Policy names of the leaderboard -> factories, resolved lazily.

Names:

* ``"zero"``, ``"random"``: :mod:`policies.base`;
* ``"consensus"`` (DESIGN.md's law, absolute velocity damping) and ``"consensus_ff"`` (the
  same with the reference velocity fed forward): :mod:`policies.consensus`;
* ``"dmpc"``: :class:`policies.dmpc.DistributedMPC` (the GPNN-based distributed MPC);
* ``"sb3:PATH"``: a learned policy as a data-only checkpoint (a folder holding ``policy.pt`` +
  ``policy.json``, as ``baselines.train`` writes; loading it cannot run code), through
  ``policies.learned.LearnedPolicy.load(path, scenario, layout, action_format)``; an SB3
  ``.zip`` given here is refused;
* ``"sb3-unsafe:PATH"``: a stable-baselines3 ``.zip`` (or a folder holding ``model.zip``),
  loaded with ``allow_pickle=True``: unpickling runs whatever code the file carries, so use it
  only for files you trust (a warning is issued).

Nothing is imported until a name is resolved, so a missing optional policy (its module not
written yet, or stable-baselines3 not installed) only fails when it is asked for, with a
:class:`PolicyError` that says what is missing. :func:`resolve` returns a picklable
:class:`PolicySpec`; worker processes rebuild the policy from it with :meth:`PolicySpec.build`.

Every spec carries a fingerprint that keys the result cache: for reference policies the hash
of the source of the policy's module and of the modules of its package that it imports,
transitively (editing ``policies/gpnn.py`` invalidates cached ``dmpc`` results, not
``consensus`` ones), for ``sb3:PATH`` the hash of ``policy.pt`` and ``policy.json``
(``sb3-unsafe:``: the zip and its ``*.obs_norm.npz``) and the training ``config.json`` where
present.
"""

from __future__ import annotations

import ast
import hashlib
import importlib
import os
from dataclasses import dataclass, field
from pathlib import Path

__all__ = [
    "CHECKPOINT_DIR",
    "PolicyError",
    "PolicySpec",
    "PolicyUnavailable",
    "REFERENCE_POLICIES",
    "available_reference_policies",
    "default_policies",
    "resolve",
]

REFERENCE_POLICIES = {
    "zero": ("policies.base", "ZeroPolicy"),
    "random": ("policies.base", "RandomPolicy"),
    "consensus": ("policies.consensus", "ConsensusPolicy"),
    "consensus_ff": ("policies.consensus", "FeedforwardConsensusPolicy"),
    "dmpc": ("policies.dmpc", "DistributedMPC"),
}
"""Reference policy name -> (module, class), imported on first use."""
SB3_PREFIX = "sb3:"
SB3_UNSAFE_PREFIX = "sb3-unsafe:"
CHECKPOINT_DIR = Path(__file__).resolve().parent / "checkpoints"
"""Where shipped checkpoints live (data-only folders holding ``policy.json`` + ``policy.pt``);
they join the default policy list. SB3 zips there are never loaded automatically."""


class PolicyError(ValueError):
    """An unknown, unavailable or incompatible policy."""


class PolicyUnavailable(PolicyError):
    """A known policy whose code (or a dependency of it) cannot be imported here."""


def _file_hash(paths) -> str:
    h = hashlib.sha256()
    for p in sorted(paths):
        h.update(Path(p).name.encode())
        h.update(Path(p).read_bytes())
    return h.hexdigest()[:16]


def _import_class(name: str):
    module, attr = REFERENCE_POLICIES[name]
    try:
        mod = importlib.import_module(module)
    except ImportError as exc:
        raise PolicyUnavailable(
            f"policy {name!r} is not available: importing {module} failed ({exc})"
        ) from exc
    try:
        return getattr(mod, attr)
    except AttributeError:
        raise PolicyUnavailable(
            f"policy {name!r} is not available: {module} defines no {attr}"
        ) from None


@dataclass(frozen=True)
class PolicySpec:
    """A resolved policy name: how to build it for an env, and its cache fingerprint.

    Parameters
    ----------
    name : str
        The name as given (``"consensus"``, ``"sb3:path/model.zip"``).
    kind : {"reference", "sb3"}
    target : str
        The reference name, or the model file's absolute path.
    fingerprint : str
        Hash of the code or model file behind the policy.
    kwargs : dict
        Constructor keyword arguments of a reference policy (default: none).
    """

    name: str
    kind: str
    target: str
    fingerprint: str
    kwargs: dict = field(default_factory=dict)

    @property
    def slug(self) -> str:
        """A file-system-safe name (cache sub-folder, plot labels)."""
        if self.kind == "sb3":
            return f"sb3-{Path(self.target).stem}-{self.fingerprint[:8]}"
        return self.name

    def build(self, env):
        """The policy for ``env`` (its scenario, observation layout and action format).

        Raises
        ------
        PolicyError
            If the policy cannot be imported, or the model does not fit the env's spaces.
        """
        base = getattr(env, "unwrapped", env)
        if self.kind == "reference":
            return _import_class(self.target).from_env(base, **self.kwargs)
        try:
            from policies.learned import LearnedPolicy
        except ImportError as exc:
            raise PolicyUnavailable(
                f"policy {self.name!r} needs policies.learned and stable-baselines3 "
                f"(pip install -e '.[rl]'): {exc}"
            ) from exc
        try:
            return LearnedPolicy.load(
                self.target, base.scenario, base.observation_layout, base.action_format,
                allow_pickle=bool(self.kwargs.get("allow_pickle", False)),
            )
        except Exception as exc:  # noqa: BLE001 - any load failure is reported as incompatible
            raise PolicyError(
                f"model {self.target} cannot act in task scenario {base.scenario.name!r} "
                f"({base.scenario.n_robots} robots, observation size "
                f"{base.observation_layout.size}): {type(exc).__name__}: {exc}"
            ) from exc


def _local_deps(path: Path) -> set[Path]:
    """``path`` and the modules of its own top-level package it imports, transitively (by the
    AST): absolute (``from policies.x import``) and relative (``from .x import``, resolved
    against the importing file's folder) imports; an import of a sub-package brings in all of
    its modules."""
    root = path.parent
    pkg = root.name
    seen: set[Path] = set()
    todo = [path]
    while todo:
        p = todo.pop()
        if p in seen:
            continue
        if p.is_dir():
            todo += sorted(p.rglob("*.py"))
            continue
        if not p.is_file():
            continue
        seen.add(p)
        for node in ast.walk(ast.parse(p.read_text(), str(p))):
            if not isinstance(node, ast.ImportFrom):
                continue
            parts = node.module.split(".") if node.module else []
            if node.level == 0:
                if not parts or parts[0] != pkg:
                    continue
                base, parts = root, parts[1:]
            else:
                base = p.parent
                for _ in range(node.level - 1):
                    base = base.parent
                if root not in (base, *base.parents):
                    continue  # above the package
            target = base.joinpath(*parts)
            if not parts:  # from . import a, b
                todo += [_module_or_package(base / a.name) for a in node.names]
            else:
                todo.append(_module_or_package(target))
    return seen


def _module_or_package(p: Path) -> Path:
    """``p.py`` if it exists, else the folder ``p`` (a sub-package: all of its modules)."""
    return p.with_suffix(".py") if p.with_suffix(".py").is_file() else p


def _reference_fingerprint(name: str) -> str:
    cls = _import_class(name)
    mod = importlib.import_module(cls.__module__)
    return _file_hash(_local_deps(Path(mod.__file__).resolve()))


def _model_files(model: Path) -> list[Path]:
    """The model and what changes its behaviour: observation statistics, training config."""
    if model.is_dir():  # a data-only checkpoint
        return [f for f in (model / "policy.pt", model / "policy.json", model / "config.json")
                if f.is_file()]
    files = [model, model.parent / (model.name.removesuffix(".zip") + ".obs_norm.npz")]
    files += [d / "config.json" for d in (model.parent, model.parent.parent)]
    return [f for f in files if f.is_file()]


def resolve(name: str) -> PolicySpec:
    """The :class:`PolicySpec` of a policy name (see the module docstring).

    Raises
    ------
    PolicyError
        Unknown name, an unavailable reference policy, or a missing / unreadable model file.
    """
    if not isinstance(name, str) or not name:
        raise PolicyError(f"a policy name must be a non-empty string, got {name!r}")
    for prefix, unsafe in ((SB3_PREFIX, False), (SB3_UNSAFE_PREFIX, True)):
        if name.startswith(prefix):
            return _learned_spec(name, name[len(prefix) :], unsafe)
    if name in REFERENCE_POLICIES:
        return PolicySpec(name, "reference", name, _reference_fingerprint(name))
    raise PolicyError(
        f"unknown policy {name!r}; choose from {sorted(REFERENCE_POLICIES)}, 'sb3:PATH' "
        "(a data-only learned checkpoint) or 'sb3-unsafe:PATH' (a trusted SB3 .zip)"
    )


def _learned_spec(name: str, path: str, unsafe: bool) -> PolicySpec:
    """The spec of ``sb3:PATH`` (data-only checkpoint) or ``sb3-unsafe:PATH`` (SB3 zip)."""
    from policies.learned_format import is_data_checkpoint

    prefix = SB3_UNSAFE_PREFIX if unsafe else SB3_PREFIX
    if not path:
        raise PolicyError(f"'{prefix}' needs a checkpoint: {prefix}path/to/checkpoint")
    p = Path(path).expanduser()
    if is_data_checkpoint(p) and not unsafe:
        p = p if p.is_dir() else p.parent
        if not os.access(p / "policy.pt", os.R_OK):
            raise PolicyError(f"policy {name!r}: {str(p / 'policy.pt')!r} is not readable")
        return PolicySpec(name, "sb3", str(p.resolve()), _file_hash(_model_files(p)))
    if p.is_dir():
        p = p / "model.zip"  # a training output folder
    elif not p.is_file() and p.with_suffix(".zip").is_file():
        p = p.with_suffix(".zip")  # SB3 saves PATH as PATH.zip
    if not p.is_file():
        raise PolicyError(f"policy {name!r}: model file {str(p)!r} does not exist")
    if not os.access(p, os.R_OK):
        raise PolicyError(f"policy {name!r}: model file {str(p)!r} is not readable")
    if not unsafe:
        raise PolicyError(
            f"policy {name!r}: {str(p)!r} is not a data-only checkpoint (policy.pt + "
            "policy.json); a stable-baselines3 zip unpickles objects and can run code: use "
            f"'{SB3_UNSAFE_PREFIX}{path}' only for a file you trust"
        )
    return PolicySpec(name, "sb3", str(p.resolve()), _file_hash(_model_files(p)),
                      {"allow_pickle": True})


def available_reference_policies() -> list[str]:
    """The reference policy names whose code imports here (in registry order)."""
    out = []
    for name in REFERENCE_POLICIES:
        try:
            _import_class(name)
        except PolicyError:
            continue
        out.append(name)
    return out


def default_policies() -> list[str]:
    """Every available reference policy plus ``sb3:`` entries for shipped checkpoints."""
    names = available_reference_policies()
    if not CHECKPOINT_DIR.is_dir():
        return names
    try:
        importlib.import_module("policies.learned")
    except ImportError:
        return names  # no adapter or no stable-baselines3: the checkpoints cannot run here
    found = [p.parent for p in CHECKPOINT_DIR.glob("*/policy.json")]  # data-only checkpoints
    for p in sorted(found):
        try:
            p = p.relative_to(Path.cwd())
        except ValueError:
            pass
        names.append(f"{SB3_PREFIX}{p}")
    return names
