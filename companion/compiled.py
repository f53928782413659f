"""casadi Functions compiled to C shared libraries and called through ctypes.

casadi's own Python call costs ~100 us, far more than the arithmetic of a small model;
a generated and compiled function called through ctypes with preallocated buffers costs
a few microseconds. Libraries are cached in :func:`companion.cache.cache_dir` under a
content hash of the generated C source, the casadi version and the compiler command, so
a changed model or flag rebuilds and an unchanged one is loaded without compiling.
"""

from __future__ import annotations

import ctypes
import json
import os
import shutil
import subprocess
import tempfile
from pathlib import Path

import casadi as ca
import numpy as np

from .cache import cache_dir, content_hash

__all__ = ["CompilerNotFound", "CompiledFunction", "compile_functions", "c_compiler", "COMPILE_FLAGS"]

COMPILE_FLAGS = ("-O3", "-fPIC", "-shared", "-fno-math-errno")


class CompilerNotFound(RuntimeError):
    """No C compiler: set $CC or install gcc/clang (Debian: apt install gcc)."""


def c_compiler() -> str:
    """Path of the C compiler: $CC, else cc, gcc or clang on PATH."""
    for name in filter(None, (os.environ.get("CC"), "cc", "gcc", "clang")):
        path = shutil.which(name)
        if path:
            return path
    raise CompilerNotFound(
        "no C compiler found (tried $CC, cc, gcc, clang): install one (e.g. 'apt install gcc') "
        "or set CC; it is needed to build the compiled model and NMPC"
    )


def compile_functions(functions: list[ca.Function], kind: str, name: str, extra_sources=()) -> Path:
    """Generate C for ``functions`` (plus ``extra_sources``, paths of C files) and compile them.

    Returns the path of the shared library in ``cache_dir(kind)/<hash>/``; reuses it when
    the hash matches. A manifest.json beside it records what went into the hash.
    """
    cc = c_compiler()
    with tempfile.TemporaryDirectory() as tmp:
        gen = ca.CodeGenerator(f"{name}.c", {"with_header": True, "casadi_real": "double", "casadi_int": "long long int"})
        for f in functions:
            gen.add(f)
        gen.generate(tmp + os.sep)
        source = Path(tmp, f"{name}.c").read_text()
        header = Path(tmp, f"{name}.h").read_text()
    extras = [(Path(p).name, Path(p).read_text()) for p in extra_sources]
    version = subprocess.run([cc, "--version"], capture_output=True, text=True).stdout.splitlines()[:1]
    manifest = {
        "name": name,
        "casadi_version": ca.__version__,
        "compiler": cc,
        "compiler_version": version,
        "flags": list(COMPILE_FLAGS),
        "functions": [f.name() for f in functions],
        "source_sha256": content_hash(source, header, extras),
    }
    digest = content_hash(manifest)[:16]
    folder = cache_dir(kind) / f"{name}-{digest}"
    lib = folder / f"lib{name}.so"
    if lib.exists():
        return lib
    folder.mkdir(parents=True, exist_ok=True)
    (folder / f"{name}.c").write_text(source)
    (folder / f"{name}.h").write_text(header)
    for fname, text in extras:
        (folder / fname).write_text(text)
    tmp_lib = folder / f".lib{name}.so.{os.getpid()}"
    cmd = [cc, *COMPILE_FLAGS, "-I", str(folder), "-o", str(tmp_lib), str(folder / f"{name}.c")]
    cmd += [str(folder / fname) for fname, _ in extras] + ["-lm"]
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode != 0:
        raise RuntimeError(f"compiling {name} failed ({' '.join(cmd)}):\n{proc.stderr[-4000:]}")
    os.replace(tmp_lib, lib)  # atomic: concurrent builders never load a half-written library
    (folder / "manifest.json").write_text(json.dumps(manifest, indent=2))
    return lib


class CompiledFunction:
    """A generated casadi function in a loaded library, called with preallocated buffers.

    Inputs and outputs are dense column vectors; call with numpy arrays (or floats) in
    the order of the casadi Function's inputs; returns a list of numpy arrays (owned by
    the caller: copies, never views of the internal buffers).
    """

    def __init__(self, lib: ctypes.CDLL, fn: ca.Function):
        name = fn.name()
        self.name = name
        self._f = getattr(lib, name)
        self._f.restype = ctypes.c_int
        self._in = [np.zeros(fn.nnz_in(i)) for i in range(fn.n_in())]
        self._out = [np.zeros(fn.nnz_out(i)) for i in range(fn.n_out())]
        sz_arg, sz_res, sz_iw, sz_w = fn.sz_arg(), fn.sz_res(), fn.sz_iw(), fn.sz_w()
        dptr = ctypes.POINTER(ctypes.c_double)
        self._arg = (dptr * max(sz_arg, 1))(*[a.ctypes.data_as(dptr) for a in self._in])
        self._res = (dptr * max(sz_res, 1))(*[r.ctypes.data_as(dptr) for r in self._out])
        self._iw = (ctypes.c_longlong * max(sz_iw, 1))()
        self._w = (ctypes.c_double * max(sz_w, 1))()
        for i in range(fn.n_in()):
            if not fn.sparsity_in(i).is_dense():
                raise ValueError(f"{name}: input {i} must be dense")

    def __call__(self, *args) -> list[np.ndarray]:
        for buf, a in zip(self._in, args):
            buf[:] = np.ravel(a)
        if self._f(self._arg, self._res, self._iw, self._w, 0) != 0:
            raise RuntimeError(f"compiled function {self.name} failed")
        return [o.copy() for o in self._out]


def load_compiled(functions: list[ca.Function], kind: str, name: str) -> dict[str, CompiledFunction]:
    """Compile (or reuse) ``functions`` and return them by name, ready to call."""
    lib = ctypes.CDLL(str(compile_functions(functions, kind, name)))
    return {f.name(): CompiledFunction(lib, f) for f in functions}
