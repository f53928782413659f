"""Where build outputs live: generated C, compiled solvers and precomputed tables.

``$FTC_CACHE_DIR`` if set, else ``$XDG_CACHE_HOME/ftc-companion``, else
``~/.cache/ftc-companion``. Nothing here is ever committed; every entry is keyed by a
content hash of its inputs so that a changed input never reuses a stale output.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

__all__ = ["cache_dir", "content_hash"]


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
