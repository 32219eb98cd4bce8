"""The launch summary of a recorded bag: messages, the plant's and controller's reports,
completeness, and Table II, all from the offline analysis (:mod:`analysis`).

``python -m recorder.summary BAG_DIR [--json]``

Exit status: 0; 3 for a lockstep bag that lacks a sample (launch.sh fails the run: in
lockstep nothing is dropped or skipped by construction, so a gap is data lost between
the nodes and the bag); 4 for a run in which the controller zeroed its effort or the
plant's safety layer latched (the last /diagnostics of each say so: launch.sh fails the
run, naming why); 1 for a bag the analysis cannot read (the reason on stderr); 2 for a
bad command line or a directory without metadata.yaml. A message the contract rejects
(a NaN state, a malformed command) is counted, never fatal.
"""

from __future__ import annotations

import sys
from pathlib import Path

from analysis.bag import BagError, open_bag
from analysis.trial import TrialAnalysis, analyse
from prosthesis_core.cost import table_ii_lines
from stack_common.cli_args import CommandLine, json_text
from stack_contract.names import CONTROLLER_NODE, PLANT_NODES

INCOMPLETE_LOCKSTEP_BAG = 3  # exit status: launch.sh fails the run
SAFETY_EVENT = 4  # exit status: zero effort or a safety latch during the run; launch.sh fails it
UNREADABLE_BAG = 1


def summary_of(trial: TrialAnalysis, bag) -> dict:
    """The summary's keys from an analysed trial."""
    c = trial.completeness
    # The plant's report: the sim's, or the hardware bridge's (the same keys).
    plant = next((trial.diagnostics[n] for n in PLANT_NODES if n in trial.diagnostics), {})
    div = trial.divergence
    return {"bag": str(bag), "samples": c.paired, "missing_samples": c.missing,
            "first_missing_sample": c.first_missing, "lost_samples": c.lost,
            "first_lost_sample": c.first_lost, "unanswered_samples": c.unanswered,
            "counts": trial.topic_counts,
            "rejected_total": trial.rejections.total, "rejected": dict(trial.rejections.counts),
            "sim": plant, "controller": trial.diagnostics.get(CONTROLLER_NODE, {}),
            "table_samples": trial.samples, "diverged": div is not None,
            "diverged_at": None if div is None else div.t, **trial.table.result_dict(div is not None)}


def summary(bag_dir) -> dict:
    bag = open_bag(bag_dir)
    # The namespace the stack ran in ('/' by default): the analysis reads the bag's topics
    # under their root names.
    return {**summary_of(analyse(bag), bag_dir), "namespace": bag.namespace or "/"}


def format_summary(s: dict) -> str:
    sim, ctrl = s["sim"], s["controller"]
    lines = [f"bag {s['bag']}: {sum(s['counts'].values())} messages"
             + (f" (namespace {s['namespace']})" if s.get("namespace", "/") != "/" else ""),
             "  " + ", ".join(f"{t} {n}" for t, n in sorted(s["counts"].items())),
             f"steps {sim.get('steps', '?')} ({sim.get('mode', '?')}), "
             f"sim time {sim.get('sim_time_s', '?')} s, "
             f"wall {sim.get('wall_time_s', '?')} s, real-time factor {sim.get('real_time_factor', '?')}",
             f"missed periods {sim.get('missed_periods', '?')}, "
             f"late commands {sim.get('late_commands', '?')}, "
             f"state->command latency p50 {sim.get('state_to_command_latency_p50_us', '?')} us, "
             f"p99 {sim.get('state_to_command_latency_p99_us', '?')} us, "
             f"max {sim.get('state_to_command_latency_max_us', '?')} us"
             + (f" (sample 0's start-up answer: {sim['first_answer_ms']} ms)"
                if sim.get("first_answer_ms") else "")
             + (f"; worst tick {sim['max_tick_lateness_us']} us late"
                if sim.get("mode") == "realtime" and "max_tick_lateness_us" in sim else ""),
             f"controller: {ctrl.get('message', '?')}; rejected {ctrl.get('rejected_total', '?')}, "
             f"compute latency p99 {ctrl.get('state_to_command_latency_p99_us', '?')} us"]
    if s["rejected_total"]:
        lines.append(f"rejected in the bag: {s['rejected_total']} message(s): "
                     + "; ".join(f"{key} ×{n}" for key, n in sorted(s["rejected"].items())))
    head = f"Table II from the bag ({s['samples']} samples, {s['missing_samples']} missing"
    if s["diverged"]:
        head += f"; {s['table_samples']} before the divergence"
    lines.append(head + "):")
    lines += table_ii_lines(s)
    return "\n".join(lines)


def completeness_problem(s: dict) -> tuple[str, str] | None:
    """("error" | "warning" | "note", why), or None for a complete bag. In lockstep nothing is
    dropped or skipped by construction: any gap is data lost between the nodes and the bag."""
    if not s["missing_samples"]:
        return None
    if s["sim"].get("mode") == "lockstep":
        return "error", (f"{s['missing_samples']} sample(s) up to the last answered one lack a state, "
                         f"reference or controller state (the first: sample {s['first_missing_sample']})")
    if s["lost_samples"]:
        return "warning", (f"{s['lost_samples']} sample(s) lack a state or reference (the first: "
                           f"sample {s['first_lost_sample']}), {s['unanswered_samples']} unanswered")
    return "note", (f"{s['unanswered_samples']} state(s) not answered: in realtime the controller "
                    "answers the newest state, and one that arrived while it was busy was skipped")


def _count(report: dict, key: str) -> int:
    try:
        return int(report.get(key, 0))
    except (TypeError, ValueError):
        return 0


def safety_problems(s: dict) -> list[str]:
    """Why the run did not leave the leg to its controller throughout, from the last
    /diagnostics of the controller (zero-effort episodes while the plant was sending) and
    of the plant (a hardware bridge's latched safety faults). [] for a run without."""
    problems = []
    ctrl = s["controller"]
    episodes = _count(ctrl, "zero_effort_events")
    if episodes:
        causes = ", ".join(f"{key.split('.', 1)[1]} ×{value}" for key, value in sorted(ctrl.items())
                           if key.startswith("zero_effort_events."))
        problems.append(f"the controller zeroed its effort {episodes} time(s) ({causes}): "
                        f"{_count(ctrl, 'zero_effort_samples')} sample(s) answered with zero effort, "
                        f"{_count(ctrl, 'zero_effort_recoveries')} recovery(ies); "
                        f"last: {ctrl.get('zero_effort_last', '?')}")
    plant = s["sim"]
    latches = _count(plant, "position_faults") + _count(plant, "other_faults")
    latched = plant.get("latched_fault", "none")
    if latches or latched not in ("none", ""):
        problems.append(f"the safety layer latched {max(latches, 1)} time(s) "
                        f"({_count(plant, 'fault_resets')} reset(s)): "
                        + (latched if latched not in ("none", "") else plant.get("last_events", "?")))
    return problems


def main(argv=None) -> int:
    parser = CommandLine(prog="python -m recorder.summary", description=__doc__.splitlines()[0])
    parser.add_argument("bag", type=Path)
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)
    if not (args.bag / "metadata.yaml").is_file():
        parser.error(f"{args.bag}: no metadata.yaml (not a finalised bag)")
    try:
        s = summary(args.bag)
    except BagError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return UNREADABLE_BAG
    s["safety"] = safety_problems(s)
    print(json_text(s) if args.json else format_summary(s))
    status = 0
    problem = completeness_problem(s)
    if problem is not None:
        level, why = problem
        print(f"{level}: {args.bag}: {why}", file=sys.stderr)
        if level == "error":
            status = INCOMPLETE_LOCKSTEP_BAG
    for why in s["safety"]:
        print(f"error: {args.bag}: {why}", file=sys.stderr)
    if s["safety"] and not status:
        status = SAFETY_EVENT
    return status


if __name__ == "__main__":
    sys.exit(main())
