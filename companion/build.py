"""Compiling C into the cache: the one place that finds the compiler, builds and installs.

Every compiled piece of the project (the NMPC solver, the plant's RK4 step, the
equilibrium search and the reference-table query) goes through :func:`build_library`:

* compiler: ``$CC``, else ``cc``, ``gcc`` or ``clang`` on PATH
  (:class:`CompilerNotFoundError` if none; :class:`BuildError` if it rejects the code);
* flags: :data:`BASE_FLAGS`, plus an explicit per-build addition where a build needs more
  (each caller states why), plus the machine's flags from ``$FTC_TARGET_CFLAGS``
  (:func:`target_flags`: e.g. ``-mcpu=cortex-a72`` on a Raspberry Pi 4, ``-mcpu=native`` on an
  Arm companion computer, ``-march=native`` on x86; none by default, for the build machine's
  architecture in general);
* cache layout: ``<root>/<name>-<hash>/`` with ``lib<name>.so``, the sources and a
  ``manifest.json``; ``<root>`` is ``cache_dir(kind)`` unless given. The hash covers the
  sources, the compiler and its version, the flags, the casadi version (for generated
  code), the machine and any build-specific ``key`` entries, so a changed input never
  reuses a stale library and an unchanged one is loaded without compiling;
* install: sources are written and compiled in a private folder, then renamed into place,
  the manifest last, so a concurrent loader never sees a partial entry; processes that need the
  same missing entry at once compile it once (:func:`companion.cache.building`).
"""

from __future__ import annotations

import functools
import json
import logging
import os
import platform
import shlex
import shutil
import subprocess
import tempfile
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

from .cache import building, cache_dir, content_hash

__all__ = ["BASE_FLAGS", "TARGET_FLAGS_ENV", "CompilerNotFoundError", "BuildError", "Build", "find_compiler", "build_library",
           "target_flags"]

log = logging.getLogger(__name__)

#: Flags of every build. -std=c99 keeps -ffp-contract=off (no fused multiply-add, so results
#: do not depend on the target's FMA support); -fno-math-errno lets sqrt/sin inline.
BASE_FLAGS = ("-O2", "-fPIC", "-shared", "-std=c99", "-fno-math-errno")

#: The environment variable of the machine's flags (:func:`target_flags`).
TARGET_FLAGS_ENV = "FTC_TARGET_CFLAGS"


class CompilerNotFoundError(RuntimeError):
    """No C compiler: set $CC or install gcc or clang (Debian: ``apt install gcc``)."""


class BuildError(RuntimeError):
    """The C compiler rejected a build (its command and output are in the message)."""


@dataclass(frozen=True)
class Build:
    """A compiled library in the cache and how it was obtained."""

    library: Path
    manifest: dict
    compiled: bool  # False: loaded from the cache
    seconds: float  # lookup (+ compilation) time


def find_compiler() -> str:
    """Path of the C compiler: ``$CC``, else cc, gcc or clang on PATH."""
    for name in filter(None, (os.environ.get("CC"), "cc", "gcc", "clang")):
        path = shutil.which(name)
        if path:
            return path
    raise CompilerNotFoundError(
        "no C compiler found (tried $CC, cc, gcc, clang): install one (e.g. 'apt install gcc') or set CC; "
        "the NMPC, the plant step and the equilibrium kernels are compiled C"
    )


def target_flags() -> tuple[str, ...]:
    """The flags for the machine the libraries run on: ``$FTC_TARGET_CFLAGS``, split as a shell
    would (e.g. ``FTC_TARGET_CFLAGS="-mcpu=cortex-a72"``); empty when unset.

    Machine options only (``-m...``: -mcpu, -march, -mtune and the like): they choose the
    instructions and their scheduling, never the arithmetic (``-std=c99`` keeps
    ``-ffp-contract=off``, so an FMA-capable target gives the same results). They are appended to
    every build's flags and so are part of its cache key: a library built for one machine is never
    loaded for another setting. Raises ValueError naming the variable for anything else.
    """
    flags = tuple(shlex.split(os.environ.get(TARGET_FLAGS_ENV, "")))
    bad = [f for f in flags if not (f.startswith("-m") and len(f) > 2)]
    if bad:
        raise ValueError(f"${TARGET_FLAGS_ENV}: only machine options (-mcpu=..., -march=..., -mtune=...) are allowed, got {bad}")
    return flags


@functools.lru_cache(maxsize=8)
def _compiler_version(cc: str) -> str:
    out = subprocess.run([cc, "--version"], capture_output=True, text=True, check=False)
    text = (out.stdout or out.stderr).strip()
    return text.splitlines()[0].strip() if text else "unknown"


def build_library(
    name: str,
    sources: Mapping[str, str],
    *,
    kind: str,
    units: Sequence[str] | None = None,
    extra_flags: Sequence[str] = (),
    casadi_version: str | None = None,
    key: Mapping | None = None,
    notes: Mapping | None = None,
    cache_root: Path | None = None,
) -> Build:
    """Compile ``sources`` into ``lib<name>.so`` in the cache, or return the cached build.

    Args:
        name: library name (also the folder prefix).
        sources: file name -> text, all written to one folder on the include path.
        kind: cache folder under :func:`companion.cache.cache_dir` (e.g. 'nmpc').
        units: the sources to compile; default every ``*.c`` (give one to compile a unity
            file that includes the others).
        extra_flags: appended to :data:`BASE_FLAGS` (a later -O level overrides -O2); the
            machine's :func:`target_flags` come last.
        casadi_version: for casadi-generated code, recorded in the manifest and the hash.
        key: further JSON entries that identify the build (hashed, recorded).
        notes: JSON entries recorded in the manifest but not hashed.
        cache_root: folder holding the ``<name>-<hash>/`` entries instead of ``cache_dir(kind)``.

    Raises:
        CompilerNotFoundError: no C compiler.
        BuildError: the compiler failed.
    """
    start = time.perf_counter()
    cc = find_compiler()
    units = sorted(n for n in sources if n.endswith(".c")) if units is None else list(units)
    if not units or not set(units) <= set(sources):
        raise ValueError(f"build {name!r}: units {units} must be among the sources {sorted(sources)}")
    manifest = {
        "name": name,
        "sources_sha256": {n: content_hash(text) for n, text in sorted(sources.items())},
        "compiled_units": units,
        "compiler": cc,
        "compiler_version": _compiler_version(cc),
        "flags": [*BASE_FLAGS, *extra_flags, *target_flags()],
        "machine": platform.machine(),
        **({"casadi_version": casadi_version} if casadi_version is not None else {}),
        **dict(key or {}),
    }
    digest = content_hash(manifest)
    manifest["hash"] = digest
    root = Path(cache_root) if cache_root is not None else cache_dir(kind)
    folder = root / f"{name}-{digest[:16]}"
    library = folder / f"lib{name}.so"
    manifest_path = folder / "manifest.json"
    cached = _cached_manifest(library, manifest_path, digest)
    if cached is not None:
        return Build(library, cached, compiled=False, seconds=time.perf_counter() - start)
    with building(folder):
        cached = _cached_manifest(library, manifest_path, digest, quiet=True)  # built by another process meanwhile
        if cached is not None:
            return Build(library, cached, compiled=False, seconds=time.perf_counter() - start)
        return _compile(name, sources, units, cc, manifest, folder, library, manifest_path, notes, start)


def _cached_manifest(library: Path, manifest_path: Path, digest: str, quiet: bool = False) -> dict | None:
    """The manifest of a complete cache entry of hash ``digest``, None if there is none (a stale one
    logged unless ``quiet``)."""
    if not (library.is_file() and manifest_path.is_file()):
        return None
    try:
        cached = json.loads(manifest_path.read_text())
    except (OSError, json.JSONDecodeError):
        cached = None
    if cached is not None and cached.get("hash") == digest:
        return cached
    if not quiet:
        log.warning("cache entry %s has a different manifest: rebuilding", library.parent)
    return None


def _compile(name, sources, units, cc, manifest, folder: Path, library: Path, manifest_path: Path, notes, start) -> Build:
    folder.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=folder, prefix=".build-") as tmp:
        work = Path(tmp)
        for fname, text in sources.items():
            (work / fname).write_text(text)
        out = work / library.name
        cmd = [cc, *manifest["flags"], "-I", str(work), *(str(work / u) for u in units), "-o", str(out), "-lm"]
        log.info("compiling %s: %s", name, " ".join(cmd))
        proc = subprocess.run(cmd, capture_output=True, text=True, check=False)
        if proc.returncode != 0:
            raise BuildError(f"C compiler failed on {name} ({' '.join(cmd)}):\n{proc.stderr.strip()[-4000:]}")
        manifest["compile_seconds"] = round(time.perf_counter() - start, 3)
        manifest.update(notes or {})
        (work / manifest_path.name).write_text(json.dumps(manifest, indent=2, sort_keys=True))
        # renames within one file system are atomic; the manifest marks the entry complete
        for fname in (*sources, library.name, manifest_path.name):
            os.replace(work / fname, folder / fname)
    return Build(library, manifest, compiled=True, seconds=time.perf_counter() - start)
