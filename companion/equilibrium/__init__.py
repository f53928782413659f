"""Dynamic equilibrium analysis (Sec. III-C, eqs. 7-9, Fig. 3) of a quadcopter with rotor faults.

Modules: :mod:`.solver` (the optimal dynamic equilibrium of one fault pattern and its Fig. 3
class), :mod:`.table` (the online reference table precomputed over the fault space and its
compiled query), :mod:`.descent` (the gentlest constant descent where no hover exists),
:mod:`.batch` (many patterns on a process pool), :mod:`.maps` (fault-pattern
grids, CSV files and plots of the feasibility maps), :mod:`.kernels` (the C kernels
``search.c`` and ``query.c`` and the array layouts they share with Python).
"""

from .batch import solve_patterns
from .descent import Descent, solve_descent
from .maps import (
    CLASS_COLOURS,
    PAIRS,
    pair_patterns,
    plot_pair_map,
    plot_single_map,
    read_csv,
    read_patterns,
    single_patterns,
    write_csv,
)
from .solver import (
    CLASSES,
    CSV_FIELDS,
    DEFAULT_BETA,
    TILT_LIMIT_RAD,
    YAW_FREE_RATE_RADPS,
    Equilibrium,
    EquilibriumSolver,
    check_effectiveness,
    circle_radius,
    classify,
    rate_from_attitude,
    solve_equilibrium,
    tilt_from_attitude,
)
from .table import AXIS, Reference, ReferenceTable, build_table, load_table, table_key, table_path

__all__ = [
    "TILT_LIMIT_RAD",
    "YAW_FREE_RATE_RADPS",
    "DEFAULT_BETA",
    "CLASSES",
    "CSV_FIELDS",
    "Equilibrium",
    "EquilibriumSolver",
    "solve_equilibrium",
    "Descent",
    "solve_descent",
    "classify",
    "rate_from_attitude",
    "tilt_from_attitude",
    "check_effectiveness",
    "circle_radius",
    "AXIS",
    "Reference",
    "ReferenceTable",
    "load_table",
    "build_table",
    "table_path",
    "table_key",
    "solve_patterns",
    "PAIRS",
    "CLASS_COLOURS",
    "pair_patterns",
    "single_patterns",
    "read_patterns",
    "write_csv",
    "read_csv",
    "plot_pair_map",
    "plot_single_map",
]
