"""Where build outputs live: generated C, compiled solvers and precomputed tables.

``$FTC_CACHE_DIR`` if set, else ``$XDG_CACHE_HOME/ftc-companion``, else
``~/.cache/ftc-companion``. Nothing here is ever committed; every entry is keyed by a
content hash of its inputs so that a changed input never reuses a stale output.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
from pathlib import Path

try:
    import fcntl
except ImportError:  # not POSIX: builds are not serialised across processes (each is still atomic)
    fcntl = None

__all__ = ["cache_dir", "content_hash", "building"]


def cache_dir(kind: str) -> Path:
    """The cache folder for ``kind`` (e.g. 'nmpc', 'equilibrium'), created if missing."""
    root = os.environ.get("FTC_CACHE_DIR")
    if root is None:
        base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
        root = os.path.join(base, "ftc-companion")
    path = Path(root) / kind
    path.mkdir(parents=True, exist_ok=True)
    return path


def content_hash(*parts) -> str:
    """SHA-256 hex digest of JSON-serialisable parts (str, numbers, lists, dicts, bytes)."""
    h = hashlib.sha256()
    for p in parts:
        if isinstance(p, bytes):
            h.update(p)
        else:
            h.update(json.dumps(p, sort_keys=True, default=str).encode())
        h.update(b"\x00")
    return h.hexdigest()


@contextlib.contextmanager
def building(entry: Path):
    """Hold the build of the cache entry ``entry`` (a file or folder path) exclusively across processes.

    Processes that find an entry missing at once (the test suite's workers, a companion started beside a
    simulator) would otherwise each build it, a minute of work for the equilibrium table: the first to
    arrive builds while the others wait here, then they find the entry and load it. The caller checks
    for the entry again inside the block. The lock is ``fcntl.flock`` on ``<entry>.lock`` beside it,
    released when the block ends or the process dies."""
    entry = Path(entry)
    if fcntl is None:
        yield
        return
    entry.parent.mkdir(parents=True, exist_ok=True)
    with open(entry.with_name(entry.name + ".lock"), "a") as lock:
        fcntl.flock(lock.fileno(), fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(lock.fileno(), fcntl.LOCK_UN)
