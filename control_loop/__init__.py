"""The real-time loop process: plant and controller in one process, one thread on the
critical path (see control_loop.process)."""
