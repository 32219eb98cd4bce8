"""Clocks and matching helpers shared by the nodes."""

from __future__ import annotations

from rclpy.clock import Clock, ClockType

STEADY = ClockType.STEADY_TIME


def steady_clock() -> Clock:
    """Wall-clock (monotonic) time for watchdogs and report timers: they must run
    even when sim time stops, e.g. when the plant has died."""
    return Clock(clock_type=STEADY)


def matched(publishers_or_subscriptions: dict, minimum: dict) -> bool:
    """True when every endpoint has at least ``minimum[name]`` matched peers."""
    for name, endpoint in publishers_or_subscriptions.items():
        need = minimum.get(name, 0)
        count = (endpoint.get_subscription_count() if hasattr(endpoint, "get_subscription_count")
                 else endpoint.get_publisher_count())
        if count < need:
            return False
    return True
