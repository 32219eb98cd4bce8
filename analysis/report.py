"""Table II as text and Markdown, the Markdown report beside the figures, and the robustness table."""

from __future__ import annotations

import math
from pathlib import Path

from prosthesis_core.cost import EFFORT_UNITS, STATE_UNITS

from .figures import FIGURES, run_label
from .trial import EFFORT_SOURCES, TrialAnalysis

# Paper Table II (docs/equations.md): nominal, −30 %, +30 %.
PAPER_TABLE = {
    "RMSE1": (0.0014, 0.0015, 0.0050), "RMSE2": (0.0078, 0.0090, 0.0070),
    "RMSE3": (0.0049, 0.0053, 0.0049), "RMSE4": (0.0089, 0.0101, 0.0148),
    "RMSE5": (0.0683, 0.0760, 0.0695), "RMSE6": (0.0317, 0.0335, 0.0410),
    "RMSU1": (514, 544, 464), "RMSU2": (170, 180, 146), "RMSU3": (102, 109, 87),
    "CostE": (1.12, 1.24, 1.56), "CostU": (1.48, 1.57, 1.30), "Cost": (2.60, 2.80, 2.86),
}
PAPER_SCALES = (1.0, 0.7, 1.3)


def table_rows(summary: dict) -> list[tuple[str, str, float]]:
    """(key, unit, value) in Table II order (None throughout for a trial that diverged)."""
    rmse = zip(summary["RMSE"] or [None] * 6, STATE_UNITS, strict=True)
    rmsu = zip(summary["RMSU"] or [None] * 3, EFFORT_UNITS, strict=True)
    rows = [(f"RMSE{i}", unit, v) for i, (v, unit) in enumerate(rmse, 1)]
    rows += [(f"RMSU{j}", unit, v) for j, (v, unit) in enumerate(rmsu, 1)]
    rows += [(key, "", summary[key]) for key in ("CostE", "CostU", "Cost")]
    return rows


def _num(value: float, key: str) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "—"
    return f"{value:.4f}" if key.startswith("Cost") else f"{value:.5g}"


def _percent(value: float, base: float) -> str:
    return f"{100 * (value - base) / base:+.1f} %".replace("-", "−")


def _setting(value) -> str:
    if value is None:
        return "unknown"
    return f"{value:g}" if isinstance(value, float) else str(value)


def status_line(trial: TrialAnalysis) -> str:
    if trial.divergence:
        return trial.divergence.describe()
    if trial.ended_early is not None:
        return f"ended early: last complete sample at t = {trial.ended_early:.3f} s"
    return "stable"


def format_text(trials: list[TrialAnalysis]) -> str:
    """Table II on the terminal, one column per trial."""
    lines = []
    for n, trial in enumerate(trials, 1):
        s = trial.settings
        lines.append(f"[{n}] {trial.path}: rate {_setting(s['rate_hz'])} Hz, {_setting(s['duration_s'])} s, "
                     f"scale {_setting(s['scale'])}, {trial.samples} samples, effort: {trial.effort}")
    head = "Table II" + "".join(f"  {'[' + str(n) + ']':>12s}" for n in range(1, len(trials) + 1))
    lines.append(head)
    summaries = [t.summary() for t in trials]
    for idx, (key, unit, _v) in enumerate(table_rows(summaries[0])):
        label = f"  {key} ({unit})" if unit else f"  {key}"
        cells = "".join(f"  {_num(table_rows(s)[idx][2], key):>12s}" for s in summaries)
        lines.append(f"{label:16s}{cells}")
    for n, trial in enumerate(trials, 1):
        lines.append(f"  [{n}] {status_line(trial)}")
    return "\n".join(lines)


def markdown_table(trials: list[TrialAnalysis], labels: list[str], *, paper: bool = False,
                   change: bool = False) -> str:
    """Table II in Markdown; ``change`` adds each column's change against the first."""
    summaries = [t.summary() for t in trials]
    header = ["", *labels]
    if change:
        header += [f"Δ {lab.split(' (')[0]} vs {labels[0]}" for lab in labels[1:]]
    if paper:
        header += ["paper nominal", "paper −30 %", "paper +30 %", "paper Δ −30 %", "paper Δ +30 %"]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    base_rows = table_rows(summaries[0])
    for idx, (key, unit, base) in enumerate(base_rows):
        values = [table_rows(s)[idx][2] for s in summaries]
        cells = [f"{key} ({unit})" if unit else f"**{key}**" if key == "Cost" else key]
        cells += [_num(v, key) for v in values]
        if change:
            for trial, v in zip(trials[1:], values[1:], strict=False):
                if trial.divergence is not None:
                    cells.append(f"diverged at {trial.divergence.t:.3f} s")
                elif trials[0].divergence is not None or not base:
                    cells.append("—")
                else:
                    cells.append(_percent(v, base))
        if paper:
            nominal, low, high = PAPER_TABLE[key]
            cells += [f"{v:g}" for v in PAPER_TABLE[key]]
            cells += [_percent(v, nominal) for v in (low, high)]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _trial_details(trial: TrialAnalysis, label: str) -> list[str]:
    s, src = trial.settings, trial.settings_source
    lines = [f"### {label}", "", f"- bag: `{trial.path}`",
             "- settings: " + ", ".join(f"{k} = {_setting(s[k])} ({src[k]})" for k in s),
             f"- status: {status_line(trial)}",
             f"- effort in Table II: {EFFORT_SOURCES[trial.effort]}",
             f"- samples in Table II: {trial.samples} (paired {trial.paired}, skipped {trial.incomplete}, "
             f"messages rejected {trial.rejections.total})",
             f"- boundary layer φ = {', '.join(f'{v:g}' for v in trial.phi)} ({trial.phi_source})",
             f"- heel strikes (Fz rising through 50 N): {len(trial.heel_strikes)}"]
    if trial.plot_stride > 1:
        lines.append(f"- figures show every {trial.plot_stride}th sample")
    for name, values in sorted(trial.diagnostics.items()):
        shown = ", ".join(f"{k} = {v}" for k, v in list(values.items())[:8])
        lines.append(f"- last diagnostics of `{name}`: {shown}")
    lines += [f"- warning: {w}" for w in trial.warnings]
    return lines + [""]


def write_markdown(trials: list[TrialAnalysis], out_dir, labels=None, *, title="Trial report",
                   paper: bool = False, change: bool | None = None, intro: str = "") -> Path:
    """report.md beside the figures: the table, each trial's details, the figures."""
    out = Path(out_dir)
    labels = [run_label(t, lab) for t, lab in zip(trials, labels or [None] * len(trials), strict=False)]
    change = len(trials) > 1 if change is None else change
    lines = [f"# {title}", ""]
    if intro:
        lines += [intro, ""]
    lines += ["## Table II (Eqs. 30–34)", "",
              "RMSE against the desired gait r = [qd, q̇d], RMSU of the efforts, and the normalised costs; "
              "none for a trial that diverged (it did not run to its end).", "",
              markdown_table(trials, labels, paper=paper, change=change), ""]
    lines += ["## Runs", ""]
    for trial, label in zip(trials, labels, strict=False):
        lines += _trial_details(trial, label)
    lines += ["## Figures", ""]
    for name, caption in FIGURES.items():
        if (out / name).exists():
            lines += [f"![{caption}]({name})", "", f"*{caption}.*", ""]
    path = out / "report.md"
    path.write_text("\n".join(lines))
    return path
