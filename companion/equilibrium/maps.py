"""Feasibility maps of fault-tolerant flight (Fig. 3): fault patterns, CSV files and plots.

A *fault pattern* is an effectiveness vector m_hat (4,), rotor order PX4 quad-X
(1 front-right, 2 rear-left, 3 front-left, 4 rear-right). The two-rotor maps of the paper
vary a pair on a square grid from 0 to 1 with the other rotors healthy:

* ``diagonal``: rotors 1 and 2 (opposite corners, both CCW);
* ``adjacent``: rotors 1 and 3 (the two front rotors, CCW and CW).

``single`` varies each rotor alone. Any other list of patterns (three or four faulty
rotors included) can be solved with :func:`companion.equilibrium.batch.solve_patterns` and
written with :func:`write_csv`. matplotlib is imported by the plot functions only.

Cells without a hover in the gyro range (classes c, d) that have a descending equilibrium
(:mod:`.descent`) are shaded by its acceleration a (m/s^2, a colour bar) when the plot is
given the descents (:func:`descent_accelerations`); the hover cells keep the Fig. 3 colours,
and cells with no equilibrium even descending stay grey.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Iterable, Sequence
from pathlib import Path

import numpy as np

from ..config import Vehicle
from .kernels import CLASS_LETTERS
from .solver import CLASSES, CSV_FIELDS, Equilibrium

__all__ = [
    "PAIRS",
    "pair_patterns",
    "single_patterns",
    "read_patterns",
    "write_csv",
    "read_csv",
    "plot_pair_map",
    "plot_single_map",
    "descent_accelerations",
    "CLASS_COLOURS",
    "DESCENT_COLOURMAP",
]

#: Faulty rotor indices (0-based) of the paper's two-rotor maps.
PAIRS = {"diagonal": (0, 1), "adjacent": (0, 2)}
#: Fig. 3-like colours: a green, b yellow, c orange, d grey.
CLASS_COLOURS = {"a": "#4daf4a", "b": "#ffd92f", "c": "#ff7f00", "d": "#999999"}
#: matplotlib colour map of the descent-only cells, by the descent's acceleration
DESCENT_COLOURMAP = "RdPu"


def descent_accelerations(results: Sequence[Equilibrium], vehicle: Vehicle, workers: int = 2) -> np.ndarray:
    """The descent acceleration a (m/s^2) of every class (c)/(d) result; NaN for hovers and where no
    descent exists. The exact descent (no gyro margin), by the compiled search of :mod:`.descent`."""
    from .descent import solve_descents

    a = np.full(len(results), np.nan)
    need = [k for k, r in enumerate(results) if r.class_letter in ("c", "d")]
    if need:
        m = np.array([results[k].effectiveness for k in need], dtype=float)
        a[need] = solve_descents(m, vehicle, workers=workers)["acceleration_mps2"]
    return a


def pair_patterns(pair: str, points: int = 101) -> np.ndarray:
    """(points^2, 4) patterns of a two-rotor map; rows ordered with the first rotor outer."""
    if pair not in PAIRS:
        raise ValueError(f"pair must be one of {sorted(PAIRS)}, got {pair!r}")
    if points < 2:
        raise ValueError(f"grid points must be >= 2, got {points}")
    i, j = PAIRS[pair]
    axis = np.linspace(0.0, 1.0, points)
    a, b = np.meshgrid(axis, axis, indexing="ij")
    m = np.ones((points * points, 4))
    m[:, i] = a.ravel()
    m[:, j] = b.ravel()
    return m


def single_patterns(points: int = 101) -> np.ndarray:
    """(4 * points, 4) patterns: each rotor alone from 0 to 1, the others healthy."""
    if points < 2:
        raise ValueError(f"grid points must be >= 2, got {points}")
    axis = np.linspace(0.0, 1.0, points)
    m = np.ones((4 * points, 4))
    for r in range(4):
        m[r * points:(r + 1) * points, r] = axis
    return m


def read_patterns(path: str | Path) -> np.ndarray:
    """Fault patterns from a text file: four effectiveness values per line (spaces or
    commas), ``#`` starts a comment, blank lines ignored. Raises ValueError naming the line."""
    rows = []
    for lineno, line in enumerate(Path(path).read_text().splitlines(), start=1):
        text = line.split("#", 1)[0].replace(",", " ").split()
        if not text:
            continue
        try:
            values = [float(v) for v in text]
        except ValueError as exc:
            raise ValueError(f"{path}:{lineno}: not a number in {line.strip()!r}") from exc
        if len(values) != 4 or not all(math.isfinite(v) and v >= 0 for v in values):
            raise ValueError(f"{path}:{lineno}: need four finite effectiveness values >= 0, got {line.strip()!r}")
        rows.append(values)
    if not rows:
        raise ValueError(f"{path}: no fault patterns found")
    return np.array(rows)


def write_csv(results: Iterable[Equilibrium], path: str | Path, descents=None) -> Path:
    """One row per pattern with :data:`~companion.equilibrium.solver.CSV_FIELDS`; NaN where no equilibrium.
    With ``descents`` (:func:`descent_accelerations`) a last column ``descent_mps2`` (NaN: none or a hover)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(CSV_FIELDS + (("descent_mps2",) if descents is not None else ()))
        for k, r in enumerate(results):
            row = [v if isinstance(v, str) else repr(float(v)) for v in r.as_row()]
            w.writerow(row + ([repr(float(descents[k]))] if descents is not None else []))
    return path


def read_csv(path: str | Path) -> dict[str, np.ndarray]:
    """A map CSV back as columns: 'class' as a str array, the rest float arrays."""
    with Path(path).open(newline="") as fh:
        rows = list(csv.DictReader(fh))
    return {k: np.array([r[k] for r in rows]) if k == "class" else np.array([float(r[k]) for r in rows])
            for k in CSV_FIELDS}


def _class_index(results: Sequence[Equilibrium]) -> np.ndarray:
    return np.array([CLASS_LETTERS.index(r.class_letter) for r in results])


def plot_pair_map(results: Sequence[Equilibrium], pair: str, path: str | Path, vehicle: Vehicle, descents=None) -> Path:
    """PNG like Fig. 3: class of every cell (left) and |omega_3| (right), boundaries drawn; with
    ``descents`` (:func:`descent_accelerations`) the descent-only cells on the left shaded by a."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import BoundaryNorm, ListedColormap
    from matplotlib.patches import Patch

    i, j = PAIRS[pair]
    n = int(round(math.sqrt(len(results))))
    if n * n != len(results):
        raise ValueError(f"a pair map needs a square grid of results, got {len(results)}")
    m = np.array([r.effectiveness for r in results])
    a = m[:, i].reshape(n, n)
    b = m[:, j].reshape(n, n)
    cls = _class_index(results).reshape(n, n)
    w3 = np.abs(np.array([r.rate_radps[2] for r in results])).reshape(n, n)
    extent = (b.min(), b.max(), a.min(), a.max())
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.8), constrained_layout=True)
    cmap = ListedColormap([CLASS_COLOURS[k] for k in CLASS_LETTERS])
    ax = axes[0]
    ax.imshow(cls, origin="lower", extent=extent, cmap=cmap, norm=BoundaryNorm([-0.5, 0.5, 1.5, 2.5, 3.5], 4),
              interpolation="nearest", aspect="equal")
    if descents is not None and np.any(np.isfinite(descents)):
        a = np.asarray(descents, dtype=float).reshape(n, n)
        shade = ax.imshow(np.ma.masked_invalid(a), origin="lower", extent=extent, cmap=DESCENT_COLOURMAP,
                          vmin=0.0, vmax=vehicle.gravity_mps2, interpolation="nearest", aspect="equal")
        fig.colorbar(shade, ax=ax, label="descent a (m/s^2), no hover")
    feasible = (cls < 3).astype(float)
    ax.contour(b, a, cls, levels=[0.5, 1.5, 2.5], colors="k", linewidths=0.6)
    if 0 < feasible.sum() < feasible.size:
        ax.contour(b, a, feasible, levels=[0.5], colors="k", linewidths=1.6, linestyles="--")
    ax.legend(handles=[Patch(color=CLASS_COLOURS[k], label=f"({k}) {CLASSES[k]}") for k in CLASS_LETTERS],
              loc="upper center", bbox_to_anchor=(0.5, -0.14), fontsize=7, ncol=1, frameon=False)
    ax.set_title(f"{pair} pair: rotors {i + 1} and {j + 1} faulty")
    ax = axes[1]
    im = ax.imshow(np.where(cls < 3, w3, np.nan), origin="lower", extent=extent, cmap="viridis",
                   interpolation="nearest", aspect="equal")
    ax.contour(b, a, cls, levels=[0.5, 1.5, 2.5], colors="w", linewidths=0.8)
    fig.colorbar(im, ax=ax, label="|omega_3,de| (rad/s)")
    ax.set_title(f"optimal yaw rate; omega_max = {vehicle.gyro_limit_radps} rad/s, (d) blank")
    for ax in axes:
        ax.set_xlabel(f"effectiveness m_hat_{j + 1}")
        ax.set_ylabel(f"effectiveness m_hat_{i + 1}")
    fig.savefig(path, dpi=130)
    plt.close(fig)
    return Path(path)


def plot_single_map(results: Sequence[Equilibrium], path: str | Path, vehicle: Vehicle, descents=None) -> Path:
    """PNG for single-rotor faults: |omega_3| against m_hat_i per rotor, cells coloured by class; with
    ``descents`` (:func:`descent_accelerations`) the descent-only cells shaded by a."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.cm import ScalarMappable
    from matplotlib.colors import Normalize

    per = len(results) // 4
    fig, axes = plt.subplots(4, 1, figsize=(7, 8), sharex=True, constrained_layout=True)
    shade = ScalarMappable(Normalize(0.0, vehicle.gravity_mps2), DESCENT_COLOURMAP)
    a_all = np.full(len(results), np.nan) if descents is None else np.asarray(descents, dtype=float)
    for r, ax in enumerate(axes):
        part = results[r * per:(r + 1) * per]
        a_part = a_all[r * per:(r + 1) * per]
        mm = np.array([p.effectiveness[r] for p in part])
        w3 = np.abs([p.rate_radps[2] for p in part])
        step = mm[1] - mm[0] if len(mm) > 1 else 1.0
        for x, p, a in zip(mm, part, a_part):
            colour = shade.to_rgba(a) if np.isfinite(a) else CLASS_COLOURS[p.class_letter]
            ax.axvspan(x - step / 2, x + step / 2, color=colour, lw=0)
        ax.plot(mm, w3, "k.-", ms=2, lw=0.8)
        ax.axhline(vehicle.gyro_limit_radps, color="r", ls="--", lw=0.8)
        ax.set_ylabel(f"|omega_3| rotor {r + 1}\n(rad/s)")
    axes[-1].set_xlabel("effectiveness of the faulty rotor")
    if np.any(np.isfinite(a_all)):
        fig.colorbar(shade, ax=list(axes), label="descent a (m/s^2), no hover")
    axes[0].set_title("single-rotor faults (colours: class a green, b yellow, c orange, d grey)")
    fig.savefig(path, dpi=130)
    plt.close(fig)
    return Path(path)
