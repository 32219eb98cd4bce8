"""Read a bag of the stack back: trajectories by sample index, Table II, run reports.

A small reader of our own for the launch summary (the ``analysis`` package is the
full offline tool): MCAP via the ``mcap`` package, CDR via rclpy's deserializer.

``python -m recorder.summary BAG_DIR [--json]``
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import yaml
from mcap.reader import make_reader
from rclpy.serialization import deserialize_message

from prosthesis_core.cost import TableII, table_ii_lines
from stack_common import contract as c
from stack_common.conversions import (
    command_from_msg,
    controller_state_from_msg,
    grf_from_msg,
    joint_state_from_msg,
    reference_from_msg,
)

from .node import message_class


@dataclass
class BagTrajectories:
    """Per-topic arrays, rows sorted by sample index k."""

    k: np.ndarray  # samples with state, reference and controller state
    x: np.ndarray  # (n, 6)
    reference: np.ndarray  # (n, 9)
    u: np.ndarray  # (n, 3) from /controller/state (the command published for k)
    controller_state: np.ndarray  # (n, 27)
    grf: np.ndarray  # (n, 2) Fx, Fz
    counts: dict
    commands: np.ndarray  # (m, 3) in arrival order
    diagnostics: dict  # node name -> last values (dict)
    missing: list  # samples up to the last answered one lacking a state, reference or controller state
    unanswered: list  # those of them with a state and a reference: no controller state only

    def table(self) -> TableII:
        return TableII.from_arrays(self.x, self.reference, self.u)


def bag_file(bag_dir: Path) -> Path:
    meta = yaml.safe_load((bag_dir / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    return bag_dir / meta["relative_file_paths"][0]


def read_bag(bag_dir, rate_hz: float = c.DEFAULT_RATE_HZ) -> BagTrajectories:
    bag_dir = Path(bag_dir)
    states, refs, cstates, grfs, commands, diags = {}, {}, {}, {}, [], {}
    counts: dict[str, int] = {}
    with open(bag_file(bag_dir), "rb") as f:
        reader = make_reader(f)
        classes = {}
        for schema, channel, message in reader.iter_messages():
            topic = channel.topic
            counts[topic] = counts.get(topic, 0) + 1
            cls = classes.setdefault(schema.name, message_class(schema.name))
            msg = deserialize_message(message.data, cls)
            if topic == c.JOINT_STATES:
                s = joint_state_from_msg(msg, rate_hz)
                states[s.k] = s.state
            elif topic == c.REFERENCE:
                r = reference_from_msg(msg, rate_hz)
                refs[r.k] = r.reference
            elif topic == c.CONTROLLER_STATE:
                v = controller_state_from_msg(msg)
                cstates[int(round(v[0] * rate_hz))] = v
            elif topic == c.GRF:
                g = grf_from_msg(msg, rate_hz)
                grfs[g.k] = (g.fx, g.fz)
            elif topic == c.COMMANDS:
                commands.append(command_from_msg(msg))
            elif topic == c.DIAGNOSTICS:
                for status in msg.status:
                    diags[status.name] = {"level": int.from_bytes(status.level, "little")
                                          if isinstance(status.level, bytes) else int(status.level),
                                          "message": status.message,
                                          **{kv.key: kv.value for kv in status.values}}
    ks = sorted(k for k in states if k in refs and k in cstates)
    # Up to the last sample the controller answered: a state after it was never answered
    # (the run was stopped), not lost.
    last = max(cstates) if cstates else -1
    missing = [k for k in range(last + 1) if k not in states or k not in refs or k not in cstates]
    u_slice = c.CONTROLLER_STATE_SLICES["u"]
    return BagTrajectories(
        k=np.array(ks, dtype=np.int64),
        x=np.array([states[k] for k in ks]).reshape(-1, 6),
        reference=np.array([refs[k] for k in ks]).reshape(-1, 9),
        u=np.array([cstates[k][u_slice] for k in ks]).reshape(-1, 3),
        controller_state=np.array([cstates[k] for k in ks]).reshape(-1, c.CONTROLLER_STATE_SIZE),
        grf=np.array([grfs.get(k, (np.nan, np.nan)) for k in ks]).reshape(-1, 2),
        counts=counts, commands=np.array(commands).reshape(-1, 3), diagnostics=diags, missing=missing,
        unanswered=[k for k in missing if k in states and k in refs])


def summary(bag_dir) -> dict:
    traj = read_bag(bag_dir)
    table = traj.table()
    # The plant's report: the sim's, or the hardware bridge's (the same keys).
    sim = next((traj.diagnostics[n] for n in c.PLANT_NODES if n in traj.diagnostics), {})
    ctrl = traj.diagnostics.get(c.CONTROLLER_NODE, {})
    # A sample with its state and reference but no controller state was not answered: in
    # realtime the controller answers the newest state (a skipped one is the loop's, not
    # the bag's); in lockstep it cannot happen. A sample without state or reference is lost.
    lost = sorted(set(traj.missing) - set(traj.unanswered))
    return {"bag": str(bag_dir), "samples": int(len(traj.k)), "missing_samples": len(traj.missing),
            "first_missing_sample": traj.missing[0] if traj.missing else None,
            "lost_samples": len(lost), "first_lost_sample": lost[0] if lost else None,
            "unanswered_samples": len(traj.unanswered),
            "counts": traj.counts, "sim": sim, "controller": ctrl, **table.to_dict()}


def format_summary(s: dict) -> str:
    sim, ctrl = s["sim"], s["controller"]
    lines = [f"bag {s['bag']}: {sum(s['counts'].values())} messages",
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
             f"compute latency p99 {ctrl.get('state_to_command_latency_p99_us', '?')} us",
             f"Table II from the bag ({s['samples']} samples, {s['missing_samples']} missing):"]
    lines += table_ii_lines(s)
    return "\n".join(lines)


INCOMPLETE_LOCKSTEP_BAG = 3  # exit status: launch.sh fails the run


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


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m recorder.summary", description=__doc__)
    parser.add_argument("bag", type=Path)
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)
    if not (args.bag / "metadata.yaml").is_file():
        parser.error(f"{args.bag}: no metadata.yaml (not a finalised bag)")
    s = summary(args.bag)
    print(json.dumps(s) if args.json else format_summary(s))
    problem = completeness_problem(s)
    if problem is not None:
        level, why = problem
        print(f"{level}: {args.bag}: {why}", file=sys.stderr)
        if level == "error":
            return INCOMPLETE_LOCKSTEP_BAG
    return 0


if __name__ == "__main__":
    sys.exit(main())
