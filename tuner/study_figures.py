"""The figures of ``tuner study``: the stability map and the Cost histogram (matplotlib, Agg).

Stability map: the rollouts of each gains set binned over the spec's two ``map`` axes
(a grid or ``choice`` axis: one cell per value; a drawn axis: 12 equal bins over its
range, equal in log for ``loguniform``). Colour: the median over the cell of max G,
the sampled-data margin (stable sampling needs G < 2, dashed contour). Solid line:
the divergence boundary, where half the cell's rollouts diverge; each cell is
labelled with its percentage of diverged rollouts when there are few enough cells.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

BINS = 12
MAX_LABELLED_CELLS = 200


def _column(result, name: str) -> np.ndarray:
    from .study_spec import FACTOR_AXES

    t = result.table
    if name in FACTOR_AXES:
        return t.factors[:, FACTOR_AXES.index(name)]
    return {"scale": t.scale, "command_delay": t.command_delay, "rate_hz": t.rate_hz,
            "duration_s": t.duration_s, "gait": t.gait}[name]


def _binning(result, name: str):
    """(cell index of every scenario, number of cells, tick positions, tick labels, axis label)."""
    axis = result.spec.axes[name]
    values = _column(result, name)
    label = {"command_delay": "command delay (periods)", "rate_hz": "rate (Hz)", "duration_s": "duration (s)",
             "gait": "gait", "scale": "uniform scale"}.get(name, f"{name} factor")
    if not axis.drawn or axis.distribution == "choice":
        if name == "gait":
            index = values
            names = [Path(v).stem if v != "default" else "CSU" for v in axis.values]
        else:
            order = {v: i for i, v in enumerate(axis.values)}
            index = np.array([order[v] for v in values.tolist()], dtype=np.int64)
            names = [f"{v:g}" for v in axis.values]
        step = max(1, len(names) // 12)
        ticks = np.arange(0, len(names), step)
        return index, len(names), ticks, [names[i] for i in ticks], label
    low, high = axis.within if axis.distribution == "normal" else axis.parameters
    edges = np.geomspace(low, high, BINS + 1) if axis.distribution == "loguniform" \
        else np.linspace(low, high, BINS + 1)
    index = np.clip(np.searchsorted(edges, values, side="right") - 1, 0, BINS - 1)
    ticks = np.arange(-0.5, BINS + 0.5, 3)
    return index, BINS, ticks, [f"{edges[int(t + 0.5)]:.3g}" for t in ticks], label


def plot_stability_map(result, path: Path) -> str | None:
    """Write the map; returns why there is none (fewer than two varying axes) or None."""
    spec = result.spec
    if spec.map_axes is None:
        return "fewer than two axes vary, so there is no plane to map (give map: [x, y] with two)"
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.colors import TwoSlopeNorm
    from matplotlib.figure import Figure
    from matplotlib.lines import Line2D

    x_name, y_name = spec.map_axes
    xi, nx, xticks, xlabels, xlabel = _binning(result, x_name)
    yi, ny, yticks, ylabels, ylabel = _binning(result, y_name)
    n_scen = len(result.table)
    r = result.results
    panels = []
    for g, entry in enumerate(spec.gains):
        ids = g * n_scen + np.arange(n_scen)
        count = np.zeros((ny, nx))
        diverged = np.zeros((ny, nx))
        np.add.at(count, (yi, xi), 1)
        np.add.at(diverged, (yi, xi), r.diverged[ids])
        median_g = np.full((ny, nx), np.nan)
        gvals = r.max_g[ids]
        for cy, cx in zip(*np.nonzero(count), strict=True):
            median_g[cy, cx] = np.median(gvals[(yi == cy) & (xi == cx)])
        with np.errstate(invalid="ignore", divide="ignore"):
            fraction = np.where(count > 0, diverged / count, np.nan)
        panels.append((entry.label, count, fraction, median_g, float(np.mean(~r.diverged[ids]))))

    all_g = np.concatenate([p[3][np.isfinite(p[3])] for p in panels])
    vmin = min(float(all_g.min()) if all_g.size else 1.0, 1.5)
    vmax = max(float(all_g.max()) if all_g.size else 2.5, 2.5)
    norm = TwoSlopeNorm(vmin=vmin, vcenter=2.0, vmax=vmax)
    cols = len(panels)
    fig = Figure(figsize=(4.6 * cols + 1.2, 4.4), layout="constrained")
    axes = fig.subplots(1, cols, squeeze=False)[0]
    mesh = None
    for ax, (label, count, fraction, median_g, stable) in zip(axes, panels, strict=True):
        mesh = ax.pcolormesh(np.arange(nx + 1) - 0.5, np.arange(ny + 1) - 0.5,
                             np.ma.masked_invalid(median_g), cmap="coolwarm", norm=norm, shading="flat")
        xc, yc = np.arange(nx), np.arange(ny)
        if nx >= 2 and ny >= 2:
            filled = np.ma.masked_invalid(fraction)
            if np.nanmin(fraction) < 0.5 <= np.nanmax(fraction):
                ax.contour(xc, yc, filled, levels=[0.5], colors="black", linewidths=2.0)
            if np.nanmin(median_g) < 2.0 < np.nanmax(median_g):
                ax.contour(xc, yc, np.ma.masked_invalid(median_g), levels=[2.0], colors="white",
                           linewidths=1.2, linestyles="--")
        if nx * ny <= MAX_LABELLED_CELLS:
            for cy, cx in zip(*np.nonzero(count), strict=True):
                ax.text(cx, cy, f"{100 * fraction[cy, cx]:.0f}", ha="center", va="center", fontsize=6,
                        color="black")
        ax.set_xticks(xticks, xlabels, fontsize=7)
        ax.set_yticks(yticks, ylabels, fontsize=7)
        ax.set_xlim(-0.5, nx - 0.5)
        ax.set_ylim(-0.5, ny - 0.5)
        ax.set_xlabel(xlabel)
        ax.set_ylabel(ylabel)
        ax.set_title(f"{label}: {100 * stable:.1f} % stable", fontsize=9)
    fig.colorbar(mesh, ax=list(axes), label="median max G along the gait (stable sampling: < 2)")
    handles = [Line2D([], [], color="black", lw=2.0, label="divergence boundary (half the cell diverges)"),
               Line2D([], [], color="grey", lw=1.2, ls="--", label="G = 2")]
    fig.legend(handles=handles, loc="outside lower center", ncols=2, fontsize=7)
    title = spec.description or spec.path.name
    fig.suptitle(f"{title}\n{result.rollouts} rollouts; cell label: % of its rollouts diverged",
                 fontsize=9)
    fig.savefig(path, dpi=120)
    return None


def plot_cost_histogram(result, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.figure import Figure

    spec, r = result.spec, result.results
    n_scen = len(result.table)
    fig = Figure(figsize=(6.4, 4.0), layout="constrained")
    ax = fig.add_subplot()
    stable_all = r.cost[~r.diverged]
    if stable_all.size == 0:
        ax.text(0.5, 0.5, "no stable rollout: every rollout diverged", ha="center", va="center",
                transform=ax.transAxes)
    else:
        low, high = float(stable_all.min()), float(stable_all.max())
        bins = np.linspace(low, high if high > low else low + 1e-9, 41)
        for g, entry in enumerate(spec.gains):
            ids = g * n_scen + np.arange(n_scen)
            costs = r.cost[ids][~r.diverged[ids]]
            ax.hist(costs, bins=bins, histtype="step", lw=1.5,
                    label=f"{entry.label}: {costs.size} stable, {ids.size - costs.size} diverged (not shown)")
        ax.legend(fontsize=7)
    ax.set_xlabel("Cost (Eq. 34)")
    ax.set_ylabel("rollouts")
    ax.set_title(f"{spec.description or spec.path.name}\nCost of the stable rollouts", fontsize=9)
    ax.grid(True, alpha=0.4)
    fig.savefig(path, dpi=120)
