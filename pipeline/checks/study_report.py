"""Files of the integrator studies: CSV, a Markdown table and figures (matplotlib, Agg).

I/O only; the numbers come from ``pipeline.checks.accuracy`` and
``pipeline.checks.stability``. NaN never reaches a file: a missing value is an empty CSV
cell and a "—" in Markdown.
"""

from __future__ import annotations

import csv
import math
from pathlib import Path

from pipeline.checks.accuracy import AccuracyStudy
from pipeline.checks.stability import CLASSES, StabilityRow
from pipeline.io.atomic import write_text_atomic


def _num(x, fmt=".3g") -> str:
    return "" if x is None or (isinstance(x, float) and not math.isfinite(x)) else format(x, fmt)


def _md(x, fmt=".3g") -> str:
    return _num(x, fmt) or "—"


def _step_label(dt: float) -> str:
    return f"1/{round(1 / dt):d}" if math.isfinite(dt) and dt > 0 else "—"


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


# --------------------------------------------------------------------------- accuracy
def write_accuracy(study: AccuracyStudy, out: Path) -> list[Path]:
    """``accuracy.csv``, ``accuracy.md`` and ``accuracy.png`` in ``out``."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    paths = [out / "accuracy.csv", out / "accuracy.md", out / "accuracy.png"]
    fields = ["integrator", "declared_order", "substeps", "dt_s", "steps", "wall_s",
              "rms_error_m", "max_error_m", "force_evals", "linear_solves", "status"]
    with open(paths[0], "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(fields)
        for r in study.rows:
            w.writerow([r.integrator, study.declared(r.integrator), r.substeps, _num(r.dt, ".6g"),
                        r.steps, _num(r.wall, ".4g"), _num(r.rms_error, ".4e"),
                        _num(r.max_error, ".4e"), r.force_evals, r.linear_solves,
                        "ok" if r.ok else f"diverged: {r.diverged}"])
    write_text_atomic(paths[1], accuracy_markdown(study))
    plot_accuracy(study, paths[2])
    return paths


def accuracy_markdown(study: AccuracyStudy) -> str:
    names = list(dict.fromkeys(r.integrator for r in study.rows))
    subs = sorted({r.substeps for r in study.rows})
    lines = [f"# Work–precision: {study.shot}", "",
             f"{study.vertices} vertices, {study.frames} frames at {study.fps:g} fps "
             f"({study.horizon:g} s). Reference: {study.reference} "
             f"({study.reference_wall:.2f} s). RMS vertex error (m) at the final frame / median "
             "wall time (s); — = diverged.", ""]
    lines += [f"- {n}" for n in study.notes]
    if study.notes:
        lines.append("")
    head = ["integrator", "order", "fit", "finest"] + [f"{s}×: 1/{round(study.fps * s)} s"
                                                       for s in subs]
    lines += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for n in names:
        cells = [n, str(study.declared(n)), _md(study.orders.get(n), ".2f"),
                 _md(study.finest.get(n), ".2f")]
        by = {r.substeps: r for r in study.rows if r.integrator == n}
        for s in subs:
            r = by.get(s)
            cells.append("" if r is None else
                         (f"{r.rms_error:.2e} / {r.wall:.2f}" if r.ok else f"— / {r.wall:.2f}"))
        lines.append("| " + " | ".join(cells) + " |")
    lines += ["", "order: declared; fit: least-squares slope of log error vs log dt over the "
              "non-diverged points above the reference's noise floor; finest: the slope "
              "between the two finest such points.", ""]
    return "\n".join(lines)


def plot_accuracy(study: AccuracyStudy, path: Path) -> None:
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(6.4, 4.4), dpi=100)
    for n in dict.fromkeys(r.integrator for r in study.rows):
        # joined in step order (timings of neighbouring steps may cross on a busy machine)
        pts = [(r.wall, r.rms_error) for r in sorted(study.rows, key=lambda r: -r.dt)
               if r.integrator == n and r.ok]
        if pts:
            ax.loglog(*zip(*pts), "o-", ms=3.5, lw=1.2,
                      label=f"{n} (order {study.orders.get(n, math.nan):.1f})")
    ax.set_xlabel("wall time (s), median")
    ax.set_ylabel("RMS vertex error at the final frame (m)")
    ax.set_title(f"Work–precision, {study.shot}: {study.vertices} vertices, "
                 f"{study.horizon:g} s", fontsize=10)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


# --------------------------------------------------------------------------- stability
STABILITY_FIELDS = ["case", "integrator", "stiffness_N_per_m", "dt_s", "status", "detail",
                    "wall_s", "steps", "diverged_step", "max_strain", "energy_excess_ratio"]


def write_stability(rows: list[StabilityRow], out: Path, title: str = "") -> list[Path]:
    """``stability.csv``, ``stability.md`` and ``stability_<integrator>.png`` in ``out``."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    csv_path, md_path = out / "stability.csv", out / "stability.md"
    with open(csv_path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(STABILITY_FIELDS)
        for r in rows:
            w.writerow([r.case, r.integrator, _num(r.stiffness, "g"), _num(r.dt, ".6g"),
                        r.status, r.detail, _num(r.wall, ".4g"), r.steps,
                        "" if r.step is None else r.step, _num(r.max_strain, ".4g"),
                        _num(r.energy_ratio, ".4g")])
    write_text_atomic(md_path, stability_markdown(rows, title))
    paths = [csv_path, md_path]
    for name in dict.fromkeys(r.integrator for r in rows):
        sweep = [r for r in rows if r.integrator == name and r.case == "sweep"]
        if sweep:
            p = out / f"stability_{name}.png"
            plot_stability(sweep, name, p)
            paths.append(p)
    return paths


def _short(r: StabilityRow) -> str:
    if r.status == "diverged":
        return f"diverged @{r.step}"
    return r.status.split(":")[0]


def stability_markdown(rows: list[StabilityRow], title: str = "") -> str:
    lines = [f"# Stability{': ' + title if title else ''}", ""]
    names = list(dict.fromkeys(r.integrator for r in rows))
    sweep = [r for r in rows if r.case == "sweep"]
    if sweep:
        ks = sorted({r.stiffness for r in sweep})
        hs = sorted({r.dt for r in sweep}, reverse=True)
        lines += ["## Stiffness × step", "",
                  "Cells: class (diverged @ step index), wall time in s.", ""]
        head = ["integrator", "k (N/m)"] + [f"dt {_step_label(h)} s" for h in hs]
        lines += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
        for n in names:
            for k in ks:
                by = {r.dt: r for r in sweep if r.integrator == n and r.stiffness == k}
                cells = [n, f"{k:g}"] + [f"{_short(by[h])}, {by[h].wall:.2f}" if h in by else ""
                                         for h in hs]
                lines.append("| " + " | ".join(cells) + " |")
        lines.append("")
    extreme = [r for r in rows if r.case != "sweep"]
    if extreme:
        lines += ["## Extreme inputs", "",
                  f"At k = {extreme[0].stiffness:g} N/m. Cells: class, wall time in s.", ""]
        cases = list(dict.fromkeys(r.case for r in extreme))
        hs = sorted({r.dt for r in extreme if math.isfinite(r.dt)}, reverse=True)
        head = ["case", "dt (s)"] + names
        lines += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
        for c in cases:
            crow = [r for r in extreme if r.case == c]
            if all(r.status.startswith("rejected") for r in crow):
                lines.append(f"| {c} | — | " + f"{crow[0].status} |" + " |" * (len(names) - 1))
                continue
            for h in hs:
                by = {r.integrator: r for r in crow if r.dt == h}
                cells = [c, _step_label(h)] + [f"{_short(by[n])}, {by[n].wall:.2f}"
                                               if n in by else "" for n in names]
                lines.append("| " + " | ".join(cells) + " |")
        lines.append("")
    lines += ["Classes: " + ", ".join(CLASSES) + ". See stability.csv for the details "
              "(divergence reason, max strain, energy excess).", ""]
    return "\n".join(lines)


_COLOURS = {"stable": "#4caf50", "energy growth": "#ff9800", "strain beyond limit": "#ffeb3b",
            "diverged": "#e53935", "rejected": "#9e9e9e", "failed": "#6d4c41"}


def plot_stability(rows: list[StabilityRow], name: str, path: Path) -> None:
    """Heatmap of one integrator's sweep: stiffness (rows) × step (columns)."""
    import numpy as np

    plt = _pyplot()
    from matplotlib.colors import ListedColormap
    from matplotlib.patches import Patch

    ks = sorted({r.stiffness for r in rows})
    hs = sorted({r.dt for r in rows}, reverse=True)
    classes = list(_COLOURS)
    grid = np.full((len(ks), len(hs)), np.nan)
    fig, ax = plt.subplots(figsize=(5.2, 3.6), dpi=100)
    for r in rows:
        i, j = ks.index(r.stiffness), hs.index(r.dt)
        grid[i, j] = classes.index(r.status.split(":")[0])
        label = _short(r).replace("diverged @", "div @").replace("energy growth", "energy")
        label = label.replace("strain beyond limit", "strain")
        ax.text(j, i, f"{label}\n{r.wall:.2f} s", ha="center", va="center", fontsize=7)
    ax.imshow(grid, cmap=ListedColormap([_COLOURS[c] for c in classes]), vmin=-0.5,
              vmax=len(classes) - 0.5, aspect="auto", origin="lower")
    ax.set_xticks(range(len(hs)), [f"1/{round(1 / h)}" for h in hs])
    ax.set_yticks(range(len(ks)), [f"{k:g}" for k in ks])
    ax.set_xlabel("step dt (s)")
    ax.set_ylabel("spring stiffness (N/m)")
    ax.set_title(f"Stability: {name}", fontsize=10)
    seen = [c for c in classes if any(r.status.startswith(c) for r in rows)]
    ax.legend(handles=[Patch(color=_COLOURS[c], label=c) for c in seen], fontsize=6,
              loc="upper left", bbox_to_anchor=(1.01, 1.0), frameon=False)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
