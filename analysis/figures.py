"""The paper's Figs. 5–10 from analysed trials, one PNG each; several trials are overlaid.

Fig. 5 tracking of the six states against the desired gait, Fig. 6 the three efforts,
Fig. 7 the horizontal and vertical GRF with heel strikes marked, Fig. 8 the tracking
errors, Fig. 9 p̂ against the plant's true p (Eq. 14 at the trial's scale), Fig. 10 the
sliding variable s (Eq. 9) and s∆ (Eq. 24) with the boundary layer ±φ.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from prosthesis_core.cost import EFFORT_UNITS, STATE_UNITS  # noqa: E402
from prosthesis_core.model import N_PARAMS, parameter_vector  # noqa: E402
from prosthesis_core.params import LegParams  # noqa: E402

from .trial import TrialAnalysis  # noqa: E402

STATE_LABELS = ("$q_1$ hip", "$q_2$ thigh", "$q_3$ knee", r"$\dot q_1$ hip", r"$\dot q_2$ thigh",
                r"$\dot q_3$ knee")
EFFORT_LABELS = ("$f$ hip", r"$\tau$ thigh", r"$\tau$ knee")
SLIDING_UNITS = ("m/s", "rad/s", "rad/s")  # s = ė + λe has the units of a velocity
P_UNITS = ("kg", "kg·m", "kg·m", "kg·m²", "kg·m²", "kg·m²", "N·m·s", "N")
FIGURES = {
    "fig5_tracking.png": "Fig. 5: the six states against the desired gait",
    "fig6_efforts.png": "Fig. 6: the three efforts",
    "fig7_grf.png": "Fig. 7: horizontal and vertical ground reaction force, heel strikes marked",
    "fig8_errors.png": "Fig. 8: tracking errors x − r",
    "fig9_parameters.png": "Fig. 9: parameter estimates p̂ against the plant's true p",
    "fig10_sliding.png": "Fig. 10: sliding variable s and s∆ with the boundary layer ±φ",
}


def true_parameters(trial) -> np.ndarray | None:
    """p of Eq. 14 for the plant the trial ran: LegParams().scaled(scale)."""
    scale = trial.settings.get("scale")
    if not isinstance(scale, (int, float)):
        return None
    leg = LegParams().scaled(float(scale), geometry=bool(trial.settings.get("scale_geometry")))
    p = np.empty(N_PARAMS)
    parameter_vector(leg.as_array(), p)
    return p


def run_label(trial: TrialAnalysis, label: str | None) -> str:
    if label:
        return label
    scale = trial.settings.get("scale")
    name = Path(trial.path).name
    return f"{name} (scale {scale:g})" if isinstance(scale, (int, float)) else name


def _finish(fig, axes, path: Path, title: str, legend: bool) -> None:
    for ax in np.ravel(axes):
        ax.grid(True, alpha=0.3)
    bottom = axes[-1] if np.ndim(axes) == 2 else [np.ravel(axes)[-1]]
    for ax in np.ravel(bottom):
        ax.set_xlabel("time (s)")
    if legend:
        handles, labels = np.ravel(axes)[0].get_legend_handles_labels()
        if handles:
            fig.legend(handles, labels, loc="lower center", ncol=min(len(labels), 4), fontsize=8,
                       frameon=False)
    fig.suptitle(title)
    # Fixed margins: tight_layout measured every tick label and took half of the figures' time.
    height = fig.get_figheight()  # inches: the margins below hold the x label and the legend
    fig.subplots_adjust(left=0.09, right=0.98, bottom=(0.95 if legend else 0.55) / height,
                        top=1 - 0.6 / height, hspace=0.25, wspace=0.3)
    fig.savefig(path, dpi=110)
    plt.close(fig)


class _Shown:
    """A trial's figure data up to and including its diverging sample (as the offline loop stops)."""

    def __init__(self, trial: TrialAnalysis) -> None:
        t = trial.series["t"][:, 0]
        n = len(t) if trial.divergence is None else int(np.searchsorted(t, trial.divergence.t, "right"))
        self.series = {name: values[:n] for name, values in trial.series.items()}
        self.heel_strikes = trial.heel_strikes[trial.heel_strikes <= (t[n - 1] if n else -1.0)]
        self.divergence = trial.divergence
        self.settings = trial.settings
        self.phi = trial.phi


def write_figures(trials: list[TrialAnalysis], out_dir, labels=None) -> list[Path]:
    """Write Figs. 5–10 for one trial or several overlaid; returns the paths.

    A diverged trial is drawn up to its diverging sample, marked by a red dotted line.
    """
    labels = [run_label(t, lab) for t, lab in zip(trials, labels or [None] * len(trials), strict=False)]
    trials = [_Shown(t) for t in trials]
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    style = [dict(color=colours[(i + 1) % len(colours)], lw=1.0) for i in range(len(trials))]
    desired = dict(color="k", lw=1.0, ls="--")
    written = []

    def marker(ax, trial):
        if trial.divergence is not None:
            ax.axvline(trial.divergence.t, color="r", lw=0.8, ls=":")

    # Fig. 5 and Fig. 8: states and errors, 3 rows (joints) × 2 columns (position, velocity)
    for name, errors in (("fig5_tracking.png", False), ("fig8_errors.png", True)):
        fig, axes = plt.subplots(3, 2, figsize=(10, 8), sharex=True)
        for i in range(6):
            ax = axes[i % 3, i // 3]
            for n, (trial, st) in enumerate(zip(trials, style, strict=False)):
                t, x, r = trial.series["t"][:, 0], trial.series["x"][:, i], trial.series["ref"][:, i]
                if errors:
                    ax.plot(t, x - r, label=labels[n], **st)
                else:
                    if n == 0:
                        ax.plot(t, r, label="desired $r$", **desired)
                    ax.plot(t, x, label=labels[n], **st)
                marker(ax, trial)
            what = "error " if errors else ""
            ax.set_ylabel(f"{what}{STATE_LABELS[i]} ({STATE_UNITS[i]})")
        _finish(fig, axes, out / name, FIGURES[name], legend=True)
        written.append(out / name)

    # Fig. 6: efforts
    fig, axes = plt.subplots(3, 1, figsize=(10, 7), sharex=True)
    for j in range(3):
        for n, (trial, st) in enumerate(zip(trials, style, strict=False)):
            axes[j].plot(trial.series["t"][:, 0], trial.series["u"][:, j], label=labels[n], **st)
            marker(axes[j], trial)
        axes[j].set_ylabel(f"{EFFORT_LABELS[j]} ({EFFORT_UNITS[j]})")
    _finish(fig, axes, out / "fig6_efforts.png", FIGURES["fig6_efforts.png"], legend=True)
    written.append(out / "fig6_efforts.png")

    # Fig. 7: GRF (the paper's Fx, Fz: the foot's load on the belt) and heel strikes
    fig, axes = plt.subplots(2, 1, figsize=(10, 6), sharex=True)
    for n, (trial, st) in enumerate(zip(trials, style, strict=False)):
        t = trial.series["t"][:, 0]
        for a, (col, name) in enumerate(((0, "horizontal $F_x$"), (1, "vertical $F_z$"))):
            axes[a].plot(t, trial.series["grf"][:, col], label=labels[n], **st)
            if len(trial.heel_strikes):  # one collection, however many strides
                axes[a].vlines(trial.heel_strikes, 0, 1, transform=axes[a].get_xaxis_transform(),
                               color=st["color"], lw=0.7, ls="--",
                               label="heel strike" if (a == 0 and n == 0) else None)
            axes[a].set_ylabel(f"{name} (N)")
    _finish(fig, axes, out / "fig7_grf.png", FIGURES["fig7_grf.png"], legend=True)
    written.append(out / "fig7_grf.png")

    # Fig. 9: p̂ against the true p
    fig, axes = plt.subplots(4, 2, figsize=(10, 9), sharex=True)
    for i in range(N_PARAMS):
        ax = axes[i // 2, i % 2]
        for n, (trial, st) in enumerate(zip(trials, style, strict=False)):
            ax.plot(trial.series["t"][:, 0], trial.series["p_hat"][:, i], label=labels[n], **st)
            p_true = true_parameters(trial)
            if p_true is not None:
                ax.axhline(p_true[i], color=st["color"], lw=1.0, ls="--",
                           label="true $p$" if (i == 0 and n == 0) else None)
            marker(ax, trial)
        ax.set_ylabel(rf"$\hat p_{i + 1}$ ({P_UNITS[i]})")
    _finish(fig, axes, out / "fig9_parameters.png", FIGURES["fig9_parameters.png"], legend=True)
    written.append(out / "fig9_parameters.png")

    # Fig. 10: s and s∆ with ±φ
    fig, axes = plt.subplots(3, 2, figsize=(10, 8), sharex=True)
    for j in range(3):
        for c, (key, sym) in enumerate((("s", "$s$"), ("s_delta", r"$s_\Delta$"))):
            ax = axes[j, c]
            for n, (trial, st) in enumerate(zip(trials, style, strict=False)):
                ax.plot(trial.series["t"][:, 0], trial.series[key][:, j], label=labels[n], **st)
                marker(ax, trial)
            phi = trials[0].phi[j]
            for sign in (1, -1):
                ax.axhline(sign * phi, color="k", lw=0.8, ls="--",
                           label=r"$\pm\varphi$" if (sign == 1 and j == 0 and c == 0) else None)
            ax.set_ylabel(f"{sym} {EFFORT_LABELS[j].split()[-1]} ({SLIDING_UNITS[j]})")
    _finish(fig, axes, out / "fig10_sliding.png", FIGURES["fig10_sliding.png"], legend=True)
    written.append(out / "fig10_sliding.png")
    return written
