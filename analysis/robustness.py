"""The paper's robustness study from three recorded runs: nominal, −30 % and +30 % plants.

Writes ``robustness.md`` (Table II in three columns, each cost's change against the
nominal run, the paper's Table II and its changes beside it) and the overlaid
Figs. 5–10. A run that diverged is reported with when and which state; it has no Table
II, and its change column says so instead of a number.
"""

from __future__ import annotations

from pathlib import Path

from .figures import write_figures
from .report import write_markdown
from .trial import TrialAnalysis

EXPECTED_SCALES = (1.0, 0.7, 1.3)


def study_labels(trials: list[TrialAnalysis]) -> list[str]:
    labels = []
    for trial, expected in zip(trials, EXPECTED_SCALES, strict=False):
        scale = trial.settings.get("scale")
        scale = scale if isinstance(scale, (int, float)) else expected
        label = "nominal" if abs(scale - 1.0) < 1e-12 else f"{100 * (scale - 1):+.0f} %".replace("-", "−")
        if trial.divergence is not None:
            label += f" (diverged at {trial.divergence.t:.3f} s)"
        labels.append(label)
    return labels


def write_study(trials: list[TrialAnalysis], out_dir, command: str = "") -> Path:
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    labels = study_labels(trials)
    warnings = []
    for trial, expected in zip(trials, EXPECTED_SCALES, strict=False):
        scale = trial.settings.get("scale")
        if isinstance(scale, (int, float)) and abs(scale - expected) > 1e-9:
            warnings.append(f"`{trial.path}` ran at scale {scale:g}, the study expects {expected:g}")
    write_figures(trials, out, labels)
    intro = ("The plant's uncertain parameters (m1, m2, m3, c2, c3, I2z, I3z, f, b) scaled by 0.7, 1.0 "
             "and 1.3 (docs/equations.md reading), the controller unchanged, each run through the ROS stack "
             "in lockstep and recorded. Δ columns: change against the nominal run. The paper reports "
             "+7.7 % (−30 %) and +10 % (+30 %) in Cost. A run that diverged has no Table II (it did "
             "not run to its end): its column is empty and its label says when.")
    if command:
        intro += f"\n\nMade with:\n\n```sh\n{command}\n```"
    if warnings:
        intro += "\n\n" + "\n".join(f"- warning: {w}" for w in warnings)
    path = write_markdown(trials, out, labels, title="Robustness study (±30 %)", paper=True,
                          change=True, intro=intro)
    return path.rename(out / "robustness.md")
