"""A campaign's report: the per-class summary table and the survival maps (Fig. 3 with outcomes).

Both are drawn from the stored result rows only (:func:`sim.campaign.engine.read_results`),
so ``python -m sim campaign-report DIR`` redraws them without flying. A survival map puts
the flown outcome of each case over the Fig. 3 class predicted for its final pattern: one
panel per rotor pair of the double faults (background: the predicted class of each grid
cell, colours of :data:`companion.equilibrium.CLASS_COLOURS`) and one for the single
faults. Marks: a black dot where every case of the cell was flown, a blue triangle where its
emergency descents landed, a red cross where none was flown or landed, a half-filled dot in
between (several starts, seeds or timings per cell), a question mark for errors and timeouts.
One PNG per vehicle and controller. matplotlib is imported here only.
"""

from __future__ import annotations

import itertools
import math
from collections import defaultdict
from pathlib import Path

import numpy as np

from companion.equilibrium import CLASS_COLOURS, CLASSES

__all__ = ["summary_table", "plot_survival_maps", "write_report"]

_FAILED = ("error", "timeout")


def summary_table(rows: list[dict]) -> str:
    """Per predicted class: cases; flown, landed (an emergency descent's touchdown), fell, diverged and
    failed; median and max position error and |omega_3| of the flown; median touchdown speed and its ratio
    to the descending equilibrium's sqrt(2 a h) of the landed."""
    lines = [f"{'class':<5} {'cases':>6} {'flown':>6} {'landed':>6} {'fell':>5} {'diverged':>8} {'error':>6} "
             f"{'flown %':>7} {'median max err (mm)':>19} {'worst max err (mm)':>18} {'median |w3| (rad/s)':>19} "
             f"{'landed at (m/s)':>15} {'/ sqrt(2ah)':>11}  description"]
    for letter in sorted({r["predicted_class"] for r in rows} | set("abcd")):
        part = [r for r in rows if r["predicted_class"] == letter]
        if not part and letter not in "abcd":
            continue
        count = _counts(part)
        flown = [r for r in part if r["outcome"] == "flown"]
        landed = [r for r in part if r["outcome"] == "landed"]
        err = [r["max_position_error_m"] * 1e3 for r in flown]
        yaw = [abs(r["steady_yaw_rate_radps"]) for r in flown]
        speed = [r["touchdown_vertical_speed_mps"] for r in landed]
        ratio = [r["touchdown_speed_ratio"] for r in landed if math.isfinite(r["touchdown_speed_ratio"])]
        share = f"{100 * len(flown) / len(part):.1f}" if part else "-"
        lines.append(
            f"{letter or '?':<5} {len(part):>6} {count['flown']:>6} {count['landed']:>6} {count['fell']:>5} "
            f"{count['diverged']:>8} {count['failed']:>6} {share:>7} "
            f"{_fmt(np.median(err) if err else math.nan):>19} {_fmt(max(err) if err else math.nan):>18} "
            f"{_fmt(np.median(yaw) if yaw else math.nan, 3):>19} {_fmt(np.median(speed) if speed else math.nan):>15} "
            f"{_fmt(np.median(ratio) if ratio else math.nan, 3):>11}  {CLASSES.get(letter, 'not solved (worker lost)')}"
        )
    total = _counts(rows)
    lines.append(f"{'all':<5} {len(rows):>6} {total['flown']:>6} {total['landed']:>6} {total['fell']:>5} "
                 f"{total['diverged']:>8} {total['failed']:>6} {100 * total['flown'] / max(len(rows), 1):>7.1f}")
    return "\n".join(lines)


def _counts(rows) -> dict:
    out = {k: sum(r["outcome"] == k for r in rows) for k in ("flown", "landed", "fell", "diverged")}
    out["failed"] = sum(r["outcome"] in _FAILED for r in rows)
    return out


def _fmt(v, digits=2) -> str:
    return "-" if v is None or not math.isfinite(v) else f"{v:.{digits}f}"


def _healthy_except(row, rotors) -> bool:
    return all(row[f"m{r}"] == 1.0 for r in (1, 2, 3, 4) if r not in rotors)


def plot_survival_maps(rows: list[dict], out: Path) -> list[Path]:
    """One PNG per (vehicle, controller) with the survival maps of its single and double faults."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    groups = defaultdict(list)
    for r in rows:
        groups[(r["vehicle"], r["controller"])].append(r)
    written = []
    for (vehicle, controller), part in sorted(groups.items()):
        pairs = [p for p in itertools.combinations((1, 2, 3, 4), 2)
                 if any(r["faulty_rotors"] == f"{p[0]},{p[1]}" for r in part)]
        singles = [r for r in part if len(r["faulty_rotors"]) == 1]
        panels = len(pairs) + (1 if singles else 0)
        if panels == 0:
            continue
        cols = min(panels, 4)
        nrows = math.ceil(panels / cols)
        fig, axes = plt.subplots(nrows, cols, figsize=(3.6 * cols, 3.5 * nrows + 0.8), squeeze=False,
                                 constrained_layout=True)
        flat = list(axes.ravel())
        for ax, (i, j) in zip(flat, pairs):
            cells = _cells([r for r in part if r["faulty_rotors"] in (f"{i},{j}", f"{i}", f"{j}", "")
                            and _healthy_except(r, (i, j))], lambda r: (r[f"m{j}"], r[f"m{i}"]))
            _draw(ax, cells)
            ax.set_xlabel(f"m{j}")
            ax.set_ylabel(f"m{i}")
            ax.set_title(f"rotors {i} and {j}", fontsize=9)
        if singles:
            ax = flat[len(pairs)]
            cells = _cells(singles, lambda r: (r[f"m{int(r['faulty_rotors'])}"], int(r["faulty_rotors"])))
            _draw(ax, cells, step_y=1.0)
            ax.set_yticks([1, 2, 3, 4])
            ax.set_xlabel("effectiveness of the faulty rotor")
            ax.set_ylabel("faulty rotor")
            ax.set_title("single faults", fontsize=9)
        for ax in flat[panels:]:
            ax.axis("off")
        handles = [Patch(color=CLASS_COLOURS[k], label=f"predicted ({k})") for k in "abcd"] + [
            Line2D([], [], ls="", marker="o", color="k", label="all flown"),
            Line2D([], [], ls="", marker="o", color="k", fillstyle="left", label="some flown"),
            Line2D([], [], ls="", marker="x", color="r", label="none flown"),
            Line2D([], [], ls="", marker="v", color="b", label="landed (emergency descent)"),
            Line2D([], [], ls="", marker="$?$", color="k", label="error / timeout"),
        ]
        fig.legend(handles=handles, loc="outside lower center", ncol=8, fontsize=7, frameon=False)
        fig.suptitle(f"survival map: vehicle {vehicle}, controller {controller}", fontsize=10)
        path = Path(out) / f"survival_{_slug(vehicle)}_{_slug(controller)}.png"
        fig.savefig(path, dpi=110)
        plt.close(fig)
        written.append(path)
    return written


def _cells(rows, key) -> dict:
    """(x, y) -> (predicted class, flown, diverged or fell, failed, landed) counts of the rows drawn at that point."""
    cells = {}
    for r in rows:
        k = key(r)
        cls, flown, div, failed, landed = cells.get(k, (r["predicted_class"], 0, 0, 0, 0))
        cells[k] = (cls, flown + (r["outcome"] == "flown"), div + (r["outcome"] in ("diverged", "fell")),
                    failed + (r["outcome"] in _FAILED), landed + (r["outcome"] == "landed"))
    return cells


def _draw(ax, cells, step_y=None) -> None:
    xs = np.array([k[0] for k in cells])
    ys = np.array([k[1] for k in cells])
    step_x = _spacing(xs)
    step_y = step_y or _spacing(ys)
    for (x, y), (cls, *_counts) in cells.items():
        ax.add_patch(_rect(x, y, step_x, step_y, CLASS_COLOURS.get(cls, "#ffffff")))
    for (x, y), (_cls, flown, div, failed, landed) in cells.items():
        if landed and not flown:
            ax.plot(x, y, "v", color="b", ms=4, fillstyle="full" if not div else "left")
        elif flown and not div:
            ax.plot(x, y, "o", color="k", ms=3)
        elif flown:
            ax.plot(x, y, "o", color="k", ms=4, fillstyle="left")
        elif div:
            ax.plot(x, y, "x", color="r", ms=4)
        if failed:
            ax.plot(x, y, marker="$?$", color="k", ms=5)
    ax.set_xlim(xs.min() - step_x / 2, xs.max() + step_x / 2)
    ax.set_ylim(ys.min() - step_y / 2, ys.max() + step_y / 2)


def _spacing(values) -> float:
    """Cell width: the grid step, at most 0.1 (random draws have no grid)."""
    d = np.diff(np.unique(values))
    return min(float(d.min()), 0.1) if d.size else 0.1


def _rect(x, y, w, h, colour):
    from matplotlib.patches import Rectangle

    return Rectangle((x - w / 2, y - h / 2), w, h, color=colour, lw=0)


def _slug(text: str) -> str:
    return "".join(c if c.isalnum() or c in "-_" else "-" for c in text)


def write_report(rows: list[dict], out: Path) -> tuple[str, list[Path]]:
    """``out/summary.txt`` and the survival maps; returns the summary and the files written."""
    out = Path(out)
    table = summary_table(rows)
    (out / "summary.txt").write_text(table + "\n")
    return table, [out / "summary.txt", *plot_survival_maps(rows, out)]
