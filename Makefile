# The README's two commands: `make demo` (the main job) and `make test`.
# Both create .venv at the repository root when it is missing and install the stack.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
TF2_MSGS := $(VENV)/.tf2_msgs

.PHONY: venv demo test test-fast lint bench reproduce clean

# `make` alone: the venv with the stack, its dev tools and colcon (README, "For ROS 2 users").
venv: $(TF2_MSGS)
.DEFAULT_GOAL := venv

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --disable-pip-version-check -e '.[dev]'
	touch $(STAMP)

# tf2_msgs (for /tf): ROS installs ship it, the PyPI wheels do not; built into the venv
# from ros2_ws/interfaces when it does not import (about 15 s).
$(TF2_MSGS): $(STAMP) ros2_ws/interfaces/tf2_msgs/CMakeLists.txt ros2_ws/interfaces/tf2_msgs/msg/TFMessage.msg
	$(PY) -c 'import tf2_msgs.msg' 2>/dev/null || ros2_ws/interfaces/install_tf2_msgs.sh $(VENV)
	touch $(TF2_MSGS)

# The paper's 4 s trial through the ROS stack (lockstep) into bags/demo, then its report.
demo: $(TF2_MSGS)
	rm -rf bags/demo
	PYTHON=$(PY) ros2_ws/launch.sh --duration 4 --bag bags/demo
	$(PY) -m analysis report bags/demo --plots bags/demo/figures

# The offline reproduction of Table II (no ROS): docs/reproduction.md.
reproduce: $(TF2_MSGS)
	for k in 1.0 0.7 1.3; do for r in 1000 10000; do $(PY) -m tuner evaluate --scale $$k --rate $$r; done; done

# The whole suite; test-fast leaves out the tests that start the stack's processes
# (pytest marker `processes`). Both start ROS nodes: on a shared machine, run them
# under the `isolated` wrapper.
test: $(TF2_MSGS)
	$(PY) -m pytest

test-fast: $(TF2_MSGS)
	$(PY) -m pytest -m "not processes"

SCRIPTS := ros2_ws/launch.sh ros2_ws/robustness.sh .ci/run ros2_ws/interfaces/install_tf2_msgs.sh

# ruff on the Python, shellcheck on the shell scripts
lint: $(TF2_MSGS)
	$(PY) -m ruff check prosthesis_core tuner analysis stack_common stack_contract sim_node controller_node \
		reference_node recorder hardware_bridge rig_emulator leg_description live_view control_loop benchmarks tests ros2_ws/src
	$(VENV)/bin/shellcheck $(SCRIPTS)

# Speed figures (printed, never asserted); run on a quiet machine. See docs/*.md.
bench: $(TF2_MSGS)
	$(PY) benchmarks/bench_core.py
	$(PY) benchmarks/bench_pso.py
	$(PY) benchmarks/bench_study.py
	$(PY) benchmarks/bench_analysis.py
	$(PY) benchmarks/bench_contract.py
	$(PY) benchmarks/bench_recorder.py
	$(PY) benchmarks/bench_ros.py
	$(PY) benchmarks/bench_bridge.py
	$(PY) benchmarks/bench_link.py
	$(PY) benchmarks/bench_diagnostics.py
	$(PY) benchmarks/bench_gap.py
	$(PY) benchmarks/bench_live.py --lockstep 10

clean:
	rm -rf $(VENV) bags/demo
