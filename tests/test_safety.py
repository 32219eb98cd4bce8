"""The bridge's safety layer, rule by rule, with exact times."""

import math

import pytest

from hardware_bridge.safety import SafetyConfig, SafetyLayer

INSIDE = (0.0, 1.2, 0.5)


def layer(**kw):
    return SafetyLayer(SafetyConfig(**kw))


def test_no_command_yet_means_zero():
    s = layer()
    out = s.output(0.0)
    assert out.effort == (0.0, 0.0, 0.0) and out.reason == "no_command"


def test_valid_command_passes_through():
    s = layer()
    assert s.on_command([100.0, -5.0, 3.0], 0.0) == "ok"
    out = s.output(0.001)
    assert out.effort == (100.0, -5.0, 3.0) and out.reason == "ok" and not out.safe_hold


def test_effort_clamp_mode_clamps_and_counts_per_joint():
    s = layer(effort_limit=(10.0, 2.0, 1.0))
    assert s.on_command([50.0, -5.0, 0.5], 0.0) == "clamped"
    assert s.output(0.0).effort == (10.0, -2.0, 0.5)
    st = s.status()
    assert st["effort_clamped.hip_vertical"] == "1" and st["effort_clamped.thigh"] == "1"
    assert st["effort_clamped.knee"] == "0"


def test_effort_reject_mode_keeps_previous_command():
    s = layer(effort_limit=(10.0, 2.0, 1.0), effort_mode="reject")
    s.on_command([1.0, 1.0, 1.0], 0.0)
    assert s.on_command([50.0, 0.0, 0.0], 0.001) == "over_limit"
    assert s.output(0.002).effort == (1.0, 1.0, 1.0)
    assert s.status()["commands_rejected.over_limit"] == "1"


@pytest.mark.parametrize("bad,reason", [
    ([1.0, 2.0], "wrong_length"), ([1.0, 2.0, 3.0, 4.0], "wrong_length"), ([], "wrong_length"),
    ([math.nan, 0.0, 0.0], "non_finite"), ([0.0, math.inf, 0.0], "non_finite"),
    ([0.0, 0.0, -math.inf], "non_finite"), (["a", 0, 0], "not_numeric"), ([[1.0, 2.0, 3.0]], "not_numeric"),
])
def test_bad_commands_rejected_and_counted(bad, reason):
    s = layer()
    s.on_command([1.0, 2.0, 3.0], 0.0)
    assert s.on_command(bad, 0.001) == reason
    assert s.output(0.002).effort == (1.0, 2.0, 3.0)  # the last valid command stands
    assert s.status()[f"commands_rejected.{reason}"] == "1"
    assert all(math.isfinite(v) for v in s.output(0.002).effort)


def test_watchdog_zero_after_timeout_and_resumes_only_on_fresh_command():
    s = layer(watchdog_s=0.010)
    s.on_command([5.0, 5.0, 5.0], 0.0)
    assert s.output(0.010).reason == "ok"  # exactly at the limit: still valid
    out = s.output(0.0101)
    assert out.effort == (0.0, 0.0, 0.0) and out.reason == "watchdog"
    assert s.status()["watchdog_trips"] == "1" and s.status()["watchdog_tripped"] == "true"
    # A bad command is not fresh: still zero.
    s.on_command([math.nan, 0, 0], 0.011)
    assert s.output(0.011).reason == "watchdog"
    # Time alone never resumes it.
    assert s.output(0.5).reason == "watchdog"
    s.on_command([6.0, 6.0, 6.0], 0.6)
    assert s.output(0.6).effort == (6.0, 6.0, 6.0)
    assert s.status()["watchdog_trips"] == "1"


def test_watchdog_damping_mode_opposes_velocity_within_limits():
    s = layer(watchdog_mode="damping", damping=(100.0, 10.0, 1.0), effort_limit=(50.0, 300.0, 250.0))
    s.on_command([5.0, 5.0, 5.0], 0.0)
    s.on_state(INSIDE, (1.0, -2.0, 3.0))
    out = s.output(0.02)
    assert out.reason == "watchdog"
    assert out.effort == (-50.0, 20.0, -3.0)  # hip clamped at its limit


def test_position_limit_latches_until_reset_inside_limits():
    s = layer(position_lower=(-0.1, 0.5, -0.2), position_upper=(0.1, 2.4, 2.0))
    s.on_command([5.0, 5.0, 5.0], 0.0)
    assert not s.on_state((0.0, 2.5, 0.5), (0, 0, 0))
    assert s.output(0.001).effort == (0.0, 0.0, 0.0)
    assert s.output(0.001).reason == "position_limit"
    assert "thigh" in s.status()["latched_fault"]
    # Back inside: still latched, and commands do not clear it.
    assert s.on_state(INSIDE, (0, 0, 0))
    s.on_command([5.0, 5.0, 5.0], 0.002)
    assert s.output(0.002).reason == "position_limit"
    # Reset refused while outside, accepted inside.
    ok, msg = s.reset((0.0, 2.5, 0.5))
    assert not ok and "thigh" in msg
    ok, msg = s.reset(INSIDE)
    assert ok and "cleared" in msg
    # After a reset the output waits for a fresh command.
    assert s.output(0.003).reason == "no_command"
    s.on_command([1.0, 1.0, 1.0], 0.004)
    assert s.output(0.004).effort == (1.0, 1.0, 1.0)
    assert s.status()["position_faults"] == "1" and s.status()["fault_resets"] == "1"


def test_position_limit_beats_watchdog_damping():
    s = layer(watchdog_mode="damping")
    s.on_state((0.5, 1.2, 0.5), (1.0, 1.0, 1.0))
    assert s.output(1.0).effort == (0.0, 0.0, 0.0)


@pytest.mark.parametrize("kw", [
    {"effort_limit": (1.0, 0.0, 1.0)}, {"effort_limit": (1.0, 1.0)}, {"effort_mode": "scale"},
    {"watchdog_s": 0.0}, {"watchdog_s": math.nan}, {"watchdog_mode": "coast"},
    {"position_lower": (0.2, 0.0, 0.0), "position_upper": (0.1, 1.0, 1.0)},
    {"damping": (-1.0, 0.0, 0.0)},
])
def test_invalid_config_refused_with_reason(kw):
    with pytest.raises(ValueError, match="SafetyConfig"):
        SafetyConfig(**kw)
