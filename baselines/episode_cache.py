"""The leaderboard's episode cache: atomic files, validated records, claims, writability.

* :func:`atomic_write`: temp file in the same folder, fsync, :func:`os.replace`; a reader sees
  the old file or the new one, never a part.
* Records are **sealed** (:func:`seal`): a ``checksum`` field, the SHA-256 of the record's cache
  key and of its other fields (canonical JSON). It is an integrity check against hand edits,
  truncation and foreign files, not a security measure (no secret: anyone can recompute it).
* Every record read back is validated (:func:`validate`): the key matches, every field the
  leaderboard reads is present with the right type, finite and in range (RMS errors, forces,
  times >= 0, saturation in [0, 1], steps and collision steps ints >= 0, ``delivered`` a bool),
  and the checksum matches. A record that fails is reported with a warning and recomputed.
* Claims (:class:`Claims`): before computing an episode a run creates ``<record>.claim``
  holding its pid and the pid's start time (``O_CREAT | O_EXCL`` under a short ``flock`` on
  ``<root>/.claims.lock``), so two runs on one cache never compute the same episode; a claim
  whose process is gone (killed, crashed) is stale and taken over. Claims assume one host.
* :func:`check_writable`: a folder is created if needed and a probe file written and removed,
  so a path under a regular file, a read-only mount or a full disk fail before any episode runs.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import math
import os
import tempfile
import warnings
from pathlib import Path

from .stats import METRICS

__all__ = [
    "CacheError",
    "Claims",
    "atomic_write",
    "check_writable",
    "checksum",
    "seal",
    "validate",
]

COUNTS = ("steps", "collision_steps", "episode")
"""Int fields that must be >= 0."""
NONNEGATIVE = tuple(m for m in METRICS if m not in COUNTS) + ("wall_time_s",)
"""Float fields that must be finite and >= 0: the metrics :mod:`.stats` aggregates (but the
counts) and the episode's wall time."""


class CacheError(OSError):
    """A cache or output folder that cannot be used (one-line message)."""


def atomic_write(path, write) -> None:
    """Create or replace ``path`` atomically: ``write(file)`` fills a temp file in the same
    folder, which is fsynced and renamed over ``path`` (:func:`os.replace`); if ``write``
    raises, the temp file is removed and ``path`` is untouched. Permissions follow the umask.
    """
    path = Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)
        with os.fdopen(fd, "w") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def checksum(record: dict, key: dict) -> str:
    """SHA-256 (hex) of the cache ``key`` and of ``record`` without its ``checksum`` field."""
    body = {k: v for k, v in record.items() if k != "checksum"}
    text = json.dumps([key, body], sort_keys=True, allow_nan=False, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()


def seal(record: dict, key: dict) -> dict:
    """``record`` with its ``checksum`` (:func:`checksum`)."""
    return {**record, "checksum": checksum(record, key)}


def validate(record, key: dict) -> str | None:
    """Why ``record`` cannot be used for cache ``key`` (a short reason), or None if it can."""
    if not isinstance(record, dict):
        return f"not an object but {type(record).__name__}"
    for k, v in key.items():
        if record.get(k) != v:
            return f"key field {k!r} is {record.get(k)!r}, expected {v!r}"
    for name in ("delivered", "compatible"):
        if not isinstance(record.get(name), bool):
            return f"{name!r} must be a bool, got {record.get(name)!r}"
    for name in COUNTS:
        v = record.get(name)
        if isinstance(v, bool) or not isinstance(v, int) or v < 0:
            return f"{name!r} must be an int >= 0, got {v!r}"
    for name in NONNEGATIVE:
        v = record.get(name)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            return f"{name!r} must be a finite number, got {v!r}"
        if v < 0:
            return f"{name!r} must be >= 0, got {v!r}"
    v = record.get("saturation_fraction")
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not 0.0 <= v <= 1.0:
        return f"'saturation_fraction' must lie in [0, 1], got {v!r}"
    if not (record.get("failure") is None or isinstance(record.get("failure"), str)):
        return f"'failure' must be a string or null, got {record.get('failure')!r}"
    if record.get("checksum") != checksum(record, key):
        return "checksum mismatch (edited or foreign record)"
    return None


def check_writable(folder, what: str) -> Path:
    """Create ``folder`` if needed and prove it writable with a probe file.

    Raises
    ------
    CacheError
        One line naming ``what`` (e.g. "output folder") and the reason.
    """
    folder = Path(folder)
    try:
        folder.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(dir=folder, prefix=".write-probe-")
        try:
            os.write(fd, b"ok")
        finally:
            os.close(fd)
            os.unlink(probe)
    except OSError as exc:
        reason = exc.strerror or type(exc).__name__
        raise CacheError(f"{what} {str(folder)!r} is not writable: {reason}") from None
    return folder


def _start_time(pid: int) -> str | None:
    """The process's start time (clock ticks since boot, /proc), or None if unknown."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    return stat.rsplit(")", 1)[-1].split()[19]


def _alive(pid: int, start: str | None) -> bool:
    """Whether ``pid`` runs and (where known) is the process that started at ``start``."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        pass  # exists, another user's
    now = _start_time(pid)
    return start is None or now is None or now == start


class Claims:
    """Per-episode claim files of this process (see the module docstring).

    Parameters
    ----------
    root : path
        The cache folder (holds ``.claims.lock``).
    """

    def __init__(self, root):
        self.root = Path(root)
        self.pid = os.getpid()
        self.token = f"{self.pid} {_start_time(self.pid)}"
        self.held: set[Path] = set()

    @contextlib.contextmanager
    def _locked(self):
        import fcntl

        fd = os.open(self.root / ".claims.lock", os.O_CREAT | os.O_RDWR, 0o666)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX)
            yield
        finally:
            os.close(fd)  # releases the lock

    def try_claim(self, record_path: Path) -> bool:
        """Claim the episode of ``record_path``: True if it is now ours (free, stale or
        already ours), False while another live process holds it."""
        claim = Path(str(record_path) + ".claim")
        claim.parent.mkdir(parents=True, exist_ok=True)
        with self._locked():
            try:
                fd = os.open(claim, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o666)
            except FileExistsError:
                if not self._stale_or_ours(claim):
                    return False
                fd = os.open(claim, os.O_WRONLY | os.O_TRUNC)
            with os.fdopen(fd, "w") as f:
                f.write(self.token)
        self.held.add(claim)
        return True

    def _stale_or_ours(self, claim: Path) -> bool:
        try:
            pid_text, _, start = claim.read_text().partition(" ")
            pid = int(pid_text)
        except (OSError, ValueError):
            return True  # unreadable or truncated: nobody can prove it is theirs
        if f"{pid} {start}" == self.token:
            return True
        start = None if start in ("", "None") else start
        return not _alive(pid, start)

    def release(self, record_path: Path) -> None:
        """Drop our claim of ``record_path`` (if held)."""
        claim = Path(str(record_path) + ".claim")
        if claim in self.held:
            self.held.discard(claim)
            claim.unlink(missing_ok=True)

    def release_all(self) -> None:
        """Drop every claim we hold."""
        for claim in list(self.held):
            claim.unlink(missing_ok=True)
        self.held.clear()


def read_record(path: Path, key: dict) -> dict | None:
    """The valid record at ``path`` for ``key``, or None (missing, unreadable or invalid: the
    two last with a warning)."""
    try:
        rec = json.loads(path.read_text())
    except FileNotFoundError:
        return None
    except (OSError, ValueError) as exc:
        warnings.warn(f"ignoring unreadable cache file {path}: {exc}", stacklevel=3)
        return None
    if isinstance(rec, dict) and any(rec.get(k) != v for k, v in key.items()):
        return None  # stale: other code, model, suite or task definition (not an error)
    reason = validate(rec, key)
    if reason is not None:
        warnings.warn(f"invalid cache record {path} ({reason}): recomputing it", stacklevel=3)
        return None
    return rec
