"""The stack's topic contract (ros2_ws/INTERFACES.md) as plain Python, without rclpy.

* :mod:`.names`: joint, topic and node names, the /controller/state layout, stamp <-> k;
* :mod:`.topics`: each topic's message type and QoS (as data);
* :mod:`.cdr`: the one CDR codec (one message, or a batch of one shape);
* :mod:`.rules`: the one table of value rules (units, bounds) and the rejection reasons;
* :mod:`.samples`: what a valid state, GRF, reference, command and controller state is,
  read one message at a time (the nodes) or a batch at a time (the offline analysis).

The nodes reach it through ``stack_common.contract`` and ``stack_common.conversions``
(rclpy QoS profiles and messages); the recorder, its summary and ``analysis`` use it
directly.
"""
