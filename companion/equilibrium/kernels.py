"""The C kernels of the equilibrium search and the table query, and the layouts they share with Python.

The arithmetic is tiny and branchy (roots of 8 quadratics per attitude sample, a 4-D
multilinear interpolation per control cycle), which numpy executes at ~100x the cost of
plain C. ``search.c``, ``descent.c`` (the maximum-weight search of the descending
equilibrium) and ``query.c`` are compiled on first use by
:func:`companion.build.build_library` into ``cache_dir('equilibrium')``; loading an existing
build never compiles.

The double arrays passed between Python and C are laid out once, here
(:data:`PROBLEM_LAYOUT`, :data:`NODE_LAYOUT`, :data:`QUERY_PARAMS`, :data:`QUERY_OUT`, the
class and source codes), and :func:`layout_header` writes them as ``des_layout.h``, which
both C files include: Python packs and reads by name, C indexes by the generated offsets.
"""

from __future__ import annotations

import ctypes
from importlib import resources

from companion.build import build_library
from companion.compiled import layout, pack
from companion.compiled import layout_header as _layout_header

__all__ = [
    "CLASS_LETTERS",
    "SOURCES",
    "PROBLEM_LAYOUT",
    "PROBLEM_SIZE",
    "NODE_LAYOUT",
    "NODE_SIZE",
    "QUERY_PARAMS",
    "QUERY_PARAMS_SIZE",
    "QUERY_OUT",
    "QUERY_OUT_SIZE",
    "pack",
    "layout_header",
    "kernel_source",
    "load_kernel",
]

#: The Fig. 3 classes; a class's code in the C kernels and the table is its index here.
CLASS_LETTERS = "abcd"
#: Where a table reference comes from; the code is the index. 'none': no equilibrium, not even a
#: descending one, at most of the interpolation weight (the values are the borrowed best effort).
SOURCES = ("exact", "interpolated", "borrowed", "none")



#: The search's problem vector (vehicle and fault): weight m g (N), A^-1 (16, row-major),
#: inertia diagonal (kg m^2), drag diagonal (N m s/rad), tie-break weight beta, bound
#: tolerance (N), bounds m_i u_min and m_i u_max of the effective thrusts (N), the weight of
#: the squared circle radius ((rad/s)^2 / m^2) and gravity (m/s^2) of the radius g tan(alpha) / psidot^2.
PROBLEM_LAYOUT, PROBLEM_SIZE = layout(
    ("weight_n", 1), ("allocation_inverse", 16), ("inertia_kgm2", 3), ("drag", 3), ("beta", 1),
    ("tolerance_n", 1), ("effective_min_n", 4), ("effective_max_n", 4), ("radius_weight", 1), ("gravity_mps2", 1),
)
#: One reference-table node: class code (Fig. 3, of the hover), own solution (1: a hover or a
#: descent of its own) or borrowed (0), the optimum's roll and pitch (rad), yaw rate
#: (rad/s), effective thrusts m_i u_i (N) and the descent's acceleration a (m/s^2, downward;
#: 0 for a hover, > 0: the node holds the descending equilibrium, solved at gravity g - a).
NODE_LAYOUT, NODE_SIZE = layout(
    ("class_code", 1), ("own_solution", 1), ("roll_rad", 1), ("pitch_rad", 1), ("yaw_rate_radps", 1),
    ("effective_thrust_n", 4), ("descent_mps2", 1),
)
#: The query's parameters: weight (N), thrust bounds (N), gyro limit omega_max and the
#: class (a) yaw-rate threshold (rad/s).
QUERY_PARAMS, QUERY_PARAMS_SIZE = layout(
    ("weight_n", 1), ("thrust_min_n", 1), ("thrust_max_n", 1), ("gyro_limit_radps", 1), ("yaw_free_radps", 1),
)
#: The query's output: class and source codes, roll and pitch (rad), yaw rate (rad/s),
#: omega_de (body, rad/s), u_de (N), (q1^2 + q2^2)_de and the descent acceleration (m/s^2, 0: hover).
QUERY_OUT, QUERY_OUT_SIZE = layout(
    ("class_code", 1), ("source_code", 1), ("roll_rad", 1), ("pitch_rad", 1), ("yaw_rate_radps", 1),
    ("rate_radps", 3), ("thrust_n", 4), ("tilt", 1), ("descent_mps2", 1),
)

_HEADER_BLOCKS = (
    ("DES_PRM", PROBLEM_LAYOUT, PROBLEM_SIZE),
    ("DES_NODE", NODE_LAYOUT, NODE_SIZE),
    ("DES_QPRM", QUERY_PARAMS, QUERY_PARAMS_SIZE),
    ("DES_QOUT", QUERY_OUT, QUERY_OUT_SIZE),
)


def layout_header() -> str:
    """``des_layout.h``: the offsets and sizes of the layouts and the class and source codes."""
    codes = {f"DES_CLASS_{letter.upper()}": code for code, letter in enumerate(CLASS_LETTERS)}
    codes.update({f"DES_SOURCE_{source.upper()}": code for code, source in enumerate(SOURCES)})
    return _layout_header(__name__, _HEADER_BLOCKS, codes)


def kernel_source(name: str) -> str:
    """The packaged C source ``name`` ('search', 'descent' or 'query')."""
    return (resources.files(__package__) / f"{name}.c").read_text()


def load_kernel(name: str) -> ctypes.CDLL:
    """Compile the kernel ``name`` ('search', 'descent' or 'query') with the layout header, or reuse the cached build."""
    sources = {f"{name}.c": kernel_source(name), "des_layout.h": layout_header()}
    return ctypes.CDLL(str(build_library(f"des_{name}", sources, kind="equilibrium").library))
