#!/usr/bin/env bash
# Launch the prosthesis stack: plant, controller, gait reference and recorder; wait for the
# trial; stop everything; finalise the bag; print a summary.
#
#   ros2_ws/launch.sh [--duration S] [--mode lockstep|realtime] [--plant sim|hardware|EXECUTABLE]
#                     [--topology composed|distributed|single-process] [--params FILE] [--scale K]
#                     [--gait FILE.csv [--gait-period S]] [--bag DIR] [--domain-id N] [--rt-priority N]
#                     [--cpu-latency US|off] [--rig HOST:PORT|emulator]   (--rig: with --plant hardware)
#                     [--clock-every N] [--background-nice N] [--namespace NS] [--loop-cpu N|auto|off]
#                     [--tf] [--live [PORT]]
#
# The run ends when the plant exits (the sim after --duration). Ctrl-C stops all nodes and
# still leaves a finalised bag. --topology: composed (default) runs the plant (the sim, or
# the hardware bridge) and the controller in one process, the loop in one thread;
# distributed, every node its own process; single-process (sim only), every node in one
# process. --rt-priority N: the loop SCHED_FIFO at N; --cpu-latency US: hold
# /dev/cpu_dma_latency at US (0: idle CPUs poll, not halt). In realtime with the sim, and
# composed with the hardware bridge, both default on (50, 0) where the process may, and a
# refusal is one warning line; --rt-priority 0 and --cpu-latency off turn them off.
# --loop-cpu N (composed): the loop thread alone on CPU N, every other thread and process of
# the stack on the other CPUs (the rig emulator, standing for the rig's own computer, beside
# the loop); auto: the last CPU, the default composed with the bridge where there are two or more.
# --plant hardware without --params runs the delay-tolerant gains
# (config/delay_tolerant_gains.yaml; the paper's: --params ros2_ws/config/paper_gains.yaml).
# --clock-every N: /clock carries every N-th sample (default 10: 100 Hz sim time).
# --background-nice N: the recorder runs at this niceness (default 10; 0 = not niced).
# On a terminal, one line of progress a second (sim time, missed periods, latency p99,
# safety state, from /diagnostics); nothing of it when the output is not a terminal.
# --namespace NS: every node in ROS namespace NS (e.g. /leg1: /leg1/joint_states ...), so
# several legs share one graph and domain; the bag holds its own leg's topics only.
# --gait FILE.csv: followed as given when it covers the trial, else looped as one loop;
# --gait-period S loops it at S (whole strides). The launch prints where the reference came from.
# --rig HOST:PORT needs the rig's key in $PROSTHESIS_RIG_KEY_FILE (or $PROSTHESIS_RIG_KEY)
# unless HOST is loopback; --rig emulator gets a fresh key for each run (docs/hardware.md).
# --tf: /robot_description and /tf from /joint_states (leg_description). --live [PORT]: a
# Foxglove WebSocket server at ws://127.0.0.1:PORT (default 8765; 0: any free port) with
# the topics, the URDF and TF, implies --tf; both run at SCHED_IDLE, below the recorder (docs/ros2.md).
# A node that dies makes this script exit 1 naming it, and so does a run in which the
# controller zeroed its effort or the safety layer latched (the summary says why); a bad
# option exits 2 before anything starts. See docs/ros_stack.md.
set -u
set -m  # each node in its own process group: Ctrl-C reaches this script, which stops them in order

HERE="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
ROOT="$(dirname "$HERE")"
PY="${PYTHON:-$ROOT/.venv/bin/python}"

DURATION=4
MODE=lockstep
PLANT=sim
PARAMS="$HERE/config/paper_gains.yaml"
SCALE=1.0
GAIT=""
GAIT_PERIOD=""
BAG=""
DOMAIN_ID=0
TOPOLOGY=""
RT_PRIORITY=""
MODE_SET=0  # --plant hardware defaults to realtime
PARAMS_SET=0  # --plant hardware defaults to the delay-tolerant gains
RIG=""
CLOCK_EVERY=10
BACKGROUND_NICE=10
CPU_LATENCY=""
NAMESPACE=""
LOOP_CPU=""
TF=0
LIVE=0
LIVE_PORT=8765

usage() {
    sed -n '2,40p' "${BASH_SOURCE[0]}" | sed 's/^# \{0,1\}//'
}
die_usage() { echo "launch.sh: $*" >&2; echo "try: launch.sh --help" >&2; exit 2; }
is_positive_number() { [[ "$1" =~ ^([0-9]+\.?[0-9]*|\.[0-9]+)([eE][-+]?[0-9]+)?$ ]] && awk -v v="$1" 'BEGIN{exit !(v > 0)}'; }
need_value() { [[ $# -ge 2 && -n "$2" && "$2" != --* ]] || die_usage "$1 needs a value"; }

while [[ $# -gt 0 ]]; do
    case "$1" in
        --duration) need_value "$@"; DURATION="$2"; shift 2 ;;
        --mode) need_value "$@"; MODE="$2"; MODE_SET=1; shift 2 ;;
        --plant) need_value "$@"; PLANT="$2"; shift 2 ;;
        --params) need_value "$@"; PARAMS="$2"; PARAMS_SET=1; shift 2 ;;
        --scale) need_value "$@"; SCALE="$2"; shift 2 ;;
        --gait) need_value "$@"; GAIT="$2"; shift 2 ;;
        --gait-period) need_value "$@"; GAIT_PERIOD="$2"; shift 2 ;;
        --bag) need_value "$@"; BAG="$2"; shift 2 ;;
        --domain-id) need_value "$@"; DOMAIN_ID="$2"; shift 2 ;;
        --topology) need_value "$@"; TOPOLOGY="$2"; shift 2 ;;
        --compose) die_usage "--compose is now --topology single-process (every node in one process)" ;;
        --rt-priority) need_value "$@"; RT_PRIORITY="$2"; shift 2 ;;
        --rig) need_value "$@"; RIG="$2"; shift 2 ;;
        --clock-every) need_value "$@"; CLOCK_EVERY="$2"; shift 2 ;;
        --background-nice) need_value "$@"; BACKGROUND_NICE="$2"; shift 2 ;;
        --cpu-latency) need_value "$@"; CPU_LATENCY="$2"; shift 2 ;;
        --namespace) need_value "$@"; NAMESPACE="$2"; shift 2 ;;
        --loop-cpu) need_value "$@"; LOOP_CPU="$2"; shift 2 ;;
        --tf) TF=1; shift ;;
        --live) LIVE=1; TF=1
                if [[ $# -ge 2 && "$2" != --* ]]; then LIVE_PORT="$2"; shift 2; else shift; fi ;;
        -h|--help) usage; exit 0 ;;
        *) die_usage "unknown option '$1'" ;;
    esac
done

is_positive_number "$DURATION" || die_usage "--duration must be a number of seconds > 0, got '$DURATION'"
is_positive_number "$SCALE" || die_usage "--scale must be a number > 0, got '$SCALE'"
[[ "$MODE" == lockstep || "$MODE" == realtime ]] || die_usage "--mode must be lockstep or realtime, got '$MODE'"
{ [[ "$DOMAIN_ID" =~ ^[0-9]+$ ]] && (( DOMAIN_ID <= 232 )); } || die_usage "--domain-id must be an integer 0..232, got '$DOMAIN_ID'"
{ [[ -z "$RT_PRIORITY" || "$RT_PRIORITY" =~ ^[0-9]+$ ]] && (( ${RT_PRIORITY:-0} <= 99 )); } \
    || die_usage "--rt-priority must be an integer 0..99, got '$RT_PRIORITY'"
{ [[ "$CLOCK_EVERY" =~ ^[0-9]+$ ]] && (( CLOCK_EVERY >= 1 )); } || die_usage "--clock-every must be an integer >= 1, got '$CLOCK_EVERY'"
{ [[ "$BACKGROUND_NICE" =~ ^[0-9]+$ ]] && (( BACKGROUND_NICE <= 19 )); } || die_usage "--background-nice must be an integer 0..19, got '$BACKGROUND_NICE'"
{ [[ -z "$CPU_LATENCY" || "$CPU_LATENCY" == off || "$CPU_LATENCY" =~ ^[0-9]{1,10}$ ]] \
    && { [[ "$CPU_LATENCY" == off ]] || (( ${CPU_LATENCY:-0} <= 2000000000 )); }; } \
    || die_usage "--cpu-latency must be an integer number of microseconds 0..2000000000 or 'off', got '$CPU_LATENCY'"
[[ -z "$NAMESPACE" || "$NAMESPACE" =~ ^(/[A-Za-z_][A-Za-z0-9_]*)+$ ]] \
    || die_usage "--namespace must be a ROS namespace such as /leg1 (/-separated names of letters, digits, _), got '$NAMESPACE'"
{ [[ "$LIVE_PORT" =~ ^[0-9]{1,5}$ ]] && (( LIVE_PORT <= 65535 )); } \
    || die_usage "--live PORT must be an integer 0..65535, got '$LIVE_PORT'"
[[ -f "$PARAMS" && -r "$PARAMS" ]] || die_usage "--params: no readable file '$PARAMS'"
[[ -z "$GAIT" || -f "$GAIT" ]] || die_usage "--gait: no file '$GAIT'"
[[ -z "$GAIT_PERIOD" ]] || is_positive_number "$GAIT_PERIOD" \
    || die_usage "--gait-period must be a number of seconds > 0, got '$GAIT_PERIOD'"
[[ -z "$GAIT_PERIOD" || -n "$GAIT" ]] || die_usage "--gait-period needs --gait FILE.csv"
# PLANT_EXTRA_READERS=N: the plant also waits for N more readers of /joint_states and /grf
# (a tool of one's own that must see the trial from sample 0, e.g. the tests' probes;
# not with --topology single-process, whose one process counts its own readers).
EXTRA_READERS="${PLANT_EXTRA_READERS:-0}"
{ [[ "$EXTRA_READERS" =~ ^[0-9]+$ ]] && (( EXTRA_READERS <= 32 )); } \
    || die_usage "PLANT_EXTRA_READERS must be an integer 0..32, got '$EXTRA_READERS'"
PLANT_CMD=()
case "$PLANT" in
    sim) PLANT_CMD=("$PY" -m sim_node) ;;
    hardware) PLANT_CMD=("$PY" -m hardware_bridge) ;;
    *)
        if [[ -x "$PLANT" && -f "$PLANT" ]]; then PLANT_CMD=("$PLANT")
        elif command -v "$PLANT" >/dev/null 2>&1; then PLANT_CMD=("$(command -v "$PLANT")")
        else die_usage "--plant must be 'sim' or an executable, '$PLANT' is neither"; fi ;;
esac
# --- --plant hardware: the hardware bridge in front of a rig or the rig emulator (docs/hardware.md) ---
RIG_HOST=""
RIG_PORT=""
if [[ "$PLANT" == hardware ]]; then
    (( MODE_SET )) || MODE=realtime
    # The paper's gains do not survive one period of delay (docs/hardware.md); said once it starts.
    (( PARAMS_SET )) || PARAMS="$HERE/config/delay_tolerant_gains.yaml"
    [[ "$MODE" == realtime ]] || die_usage "--plant hardware is realtime only (a rig has wall time), got --mode $MODE"
    [[ -n "$RIG" ]] || RIG=emulator
    if [[ "$RIG" != emulator ]]; then
        { [[ "$RIG" =~ ^([A-Za-z0-9._-]+):([0-9]+)$ ]] && (( BASH_REMATCH[2] >= 1 && BASH_REMATCH[2] <= 65535 )); } \
            || die_usage "--rig must be HOST:PORT (port 1..65535) or 'emulator', got '$RIG'"
        RIG_HOST="${BASH_REMATCH[1]}"
        RIG_PORT="${BASH_REMATCH[2]}"
    fi
elif [[ -n "$RIG" ]]; then
    die_usage "--rig needs --plant hardware"
fi
start_rig() {  # the emulator for --rig emulator (RIG_EMULATOR_ARGS: extra flags, e.g. fault injection)
    if [[ "$RIG" == emulator ]]; then
        local gait=() line="" t=0
        # A fresh key for this run only, in the run's private directory: the emulator and
        # the bridge read it from the environment (never the command line).
        "$PY" -m hardware_bridge.link keygen "$LOGS/rig.key" >/dev/null || return 1
        export PROSTHESIS_RIG_KEY_FILE="$LOGS/rig.key"
        [[ -n "$GAIT" ]] && gait=(--gait "$GAIT_PATH" --trial-duration "$DURATION" ${GAIT_PERIOD:+--gait-period "$GAIT_PERIOD"})
        # shellcheck disable=SC2086  # RIG_EMULATOR_ARGS is split into flags on purpose
        start_node rig_emulator "${ON_LOOP[@]}" "$PY" -m rig_emulator --port 0 --rate "$RATE" --scale "$SCALE" "${gait[@]}" \
            --rt-priority "$RT_PRIORITY" --stats "$LOGS/rig_emulator_stats.json" ${RIG_EMULATOR_ARGS:-}
        while (( t < 600 )) && [[ -z "$line" ]]; do
            line="$(grep -m1 -o 'listening on [0-9.]*:[0-9]*' "$LOGS/rig_emulator.log" 2>/dev/null)"
            [[ -n "$line" ]] || { alive "$(pid_of rig_emulator)" || break; sleep 0.1; t=$((t + 1)); }
        done
        if [[ -z "$line" ]]; then
            echo "launch.sh: error: the rig emulator did not start; its log:" >&2
            tail -n 25 "$LOGS/rig_emulator.log" >&2
            return 1
        fi
        line="${line#listening on }"
        RIG_HOST="${line%:*}"
        RIG_PORT="${line##*:}"
    fi
    PLANT_PARAMS+=(-p "rig_host:=$RIG_HOST" -p "rig_port:=$RIG_PORT")
    echo "launch.sh: rig $RIG_HOST:$RIG_PORT ($RIG)"
}
rig_report() {  # after the run: what the emulator saw (its counters are in its stats file)
    [[ "$PLANT" == hardware && "$RIG" == emulator && -f "$LOGS/rig_emulator.log" ]] || return 0
    grep -h "rig_emulator: stopped" "$LOGS/rig_emulator.log" || true
}
# --- end of --plant hardware ---------------------------------------------------------------------
# --- topology: the plant and the controller in one process unless asked otherwise -----------------
if [[ -z "$TOPOLOGY" ]]; then
    TOPOLOGY=distributed
    [[ "$PLANT" == sim || "$PLANT" == hardware ]] && TOPOLOGY=composed
fi
case "$TOPOLOGY" in
    composed)
        [[ "$PLANT" == sim || "$PLANT" == hardware ]] \
            || die_usage "--topology composed runs the sim or the hardware bridge in-process; --plant $PLANT runs as its own process (--topology distributed)" ;;
    single-process)
        [[ "$PLANT" == sim ]] || die_usage "--topology single-process runs the sim in-process; --plant $PLANT runs as its own process (--topology composed or distributed)" ;;
    distributed) ;;
    *) die_usage "--topology must be composed, distributed or single-process, got '$TOPOLOGY'" ;;
esac
# --- real-time settings: on by default in realtime with the sim, and composed with the bridge, where the process may
if [[ "$MODE" == realtime && ( "$PLANT" == sim || "$TOPOLOGY" == composed ) ]]; then
    [[ -n "$RT_PRIORITY" ]] || RT_PRIORITY=50
    [[ -n "$CPU_LATENCY" ]] || CPU_LATENCY=0
fi
RT_PRIORITY="${RT_PRIORITY:-0}"
[[ "$CPU_LATENCY" == off ]] && CPU_LATENCY=""
[[ -x "$PY" ]] || die_usage "no Python at $PY (run 'make test' once, or set PYTHON)"
# --- the loop's own CPU: composed only (the other topologies have no loop thread of their own)
[[ -z "$LOOP_CPU" || "$LOOP_CPU" == off || "$TOPOLOGY" == composed ]] \
    || die_usage "--loop-cpu pins the composed process's loop thread; --topology $TOPOLOGY has none"
[[ -z "$LOOP_CPU" && "$TOPOLOGY" == composed && "$PLANT" == hardware ]] && LOOP_CPU=auto
[[ "$LOOP_CPU" == off ]] && LOOP_CPU=""
ON_REST=()  # the stack's other processes: on the CPUs the loop leaves them
ON_LOOP=()  # the rig emulator: beside the loop
if [[ -n "$LOOP_CPU" ]]; then
    cpu_plan="$("$PY" -m stack_common.cpu_pin plan "$LOOP_CPU" 2>&1)" \
        || die_usage "--loop-cpu $LOOP_CPU: ${cpu_plan##*error: }"
    if [[ "$cpu_plan" == off:* ]]; then
        echo "launch.sh: --loop-cpu $LOOP_CPU: the loop not pinned: ${cpu_plan#off: }"
        LOOP_CPU=""
    else
        LOOP_CPU="${cpu_plan%% *}"
        REST_CPUS="${cpu_plan#* }"
        ON_REST=("$PY" -m stack_common.cpu_pin run "$REST_CPUS" --)
        ON_LOOP=("$PY" -m stack_common.cpu_pin run "$LOOP_CPU" --)
    fi
fi
if [[ "$PLANT" == hardware && "$RIG" != emulator ]]; then  # the rig's key, before anything starts
    key_check="$("$PY" -m hardware_bridge.link check "$RIG_HOST" 2>&1)" \
        || die_usage "--rig $RIG: ${key_check##*error: }"
fi
(( ! TF )) || "$PY" -c 'import tf2_msgs.msg' 2>/dev/null \
    || die_usage "--tf/--live need tf2_msgs: run 'make' (it builds tf2_msgs into the venv) or source ROS 2"
(( ! LIVE )) || "$PY" -c 'import foxglove' 2>/dev/null \
    || die_usage "--live needs foxglove-sdk: pip install 'prosthesis-stack[live]' (make installs it)"
[[ -n "$BAG" ]] || BAG="$ROOT/bags/run_$(date +%Y%m%d_%H%M%S)"
case "$BAG" in /*) ;; *) BAG="$PWD/$BAG" ;; esac

cd "$ROOT" || exit 2
LOGS="$(mktemp -d "${TMPDIR:-/tmp}/prosthesis_launch.XXXXXX")"
preflight=("$PY" -m stack_common.preflight --params "$PARAMS" --bag "$BAG" --duration "$DURATION" --scale "$SCALE")
[[ -n "$GAIT" ]] && preflight+=(--gait "$GAIT")
[[ -n "$GAIT_PERIOD" ]] && preflight+=(--gait-period "$GAIT_PERIOD")
# A parameter file keyed controller_node applies at the root only (rcl matches fully qualified
# names): in a namespace the controller reads the same values from a copy keyed /**/controller_node.
CONTROLLER_PARAMS="$PARAMS"
[[ -n "$NAMESPACE" ]] && CONTROLLER_PARAMS="$LOGS/controller_params.yaml" \
    && preflight+=(--write-params "$CONTROLLER_PARAMS")
PREFLIGHT="$("${preflight[@]}")" || { rm -rf "$LOGS"; exit 2; }
RATE="${PREFLIGHT%%$'\n'*}"
GAIT_INFO="${PREFLIGHT#*$'\n'}"

export ROS_DOMAIN_ID="$DOMAIN_ID"
export ROS_AUTOMATIC_DISCOVERY_RANGE="${ROS_AUTOMATIC_DISCOVERY_RANGE:-LOCALHOST}"
export PYTHONUNBUFFERED=1
export PROSTHESIS_DIE_WITH_PARENT=1  # nodes get SIGTERM if this script dies (even by SIGKILL)
# Reliable repair within 20 ms instead of Fast DDS's 3 s heartbeat (see the file).
export FASTRTPS_DEFAULT_PROFILES_FILE="${FASTRTPS_DEFAULT_PROFILES_FILE:-$HERE/config/fastdds.xml}"
# Publishers send in the calling thread instead of handing each sample to a Fast DDS
# sending thread (rmw_fastrtps's default, ASYNCHRONOUS): one thread hop less on every
# message of the lockstep critical path, 1.5x the lockstep rate here (docs/ros_stack.md).
export RMW_FASTRTPS_PUBLICATION_MODE="${RMW_FASTRTPS_PUBLICATION_MODE:-SYNCHRONOUS}"

# --- the command line of each node ------------------------------------------------------------
# Shared: the rate from the parameter file, sim time from the plant's /clock; the namespace.
NS_ARGS=()
[[ -n "$NAMESPACE" ]] && NS_ARGS=(-r "__ns:=$NAMESPACE")
COMMON=("${NS_ARGS[@]}" -p "rate_hz:=$RATE")
GAIT_ARG=()
GAIT_PATH=""
[[ -n "$GAIT" ]] && GAIT_PATH="$(cd "$(dirname "$GAIT")" && pwd)/$(basename "$GAIT")"
[[ -n "$GAIT" ]] && GAIT_ARG=(-p "gait_csv:=$GAIT_PATH")
[[ -n "$GAIT_PERIOD" ]] && GAIT_ARG+=(-p "gait_period_s:=$GAIT_PERIOD")
# In lockstep the plant waits for the controller, so its watchdogs must not fire on a busy
# machine (they would inject zero effort and break the equality with tuner evaluate).
# At most one sample is in flight: a deeper input history keeps a stray message on /joint_states
# or /grf from displacing the real one (controller_node's input_depth).
WATCHDOG=()
[[ "$MODE" == lockstep ]] && WATCHDOG=(-p state_timeout_s:=2.0 -p reference_timeout_s:=2.0 -p input_depth:=16)

# Each node's parameters (without --ros-args: the composed process takes them per node).
# Readers before the first sample: the plant's and controller's are each other and the
# recorder (2); composed, the recorder only (1): the loop reads no topic.
READERS=2
[[ "$TOPOLOGY" == composed ]] && READERS=1
plant_params() {  # after the real-time settings are known (a refused priority is 0)
    PLANT_PARAMS=(-p "rate_hz:=$RATE" -p "mode:=$MODE" -p "duration_s:=$DURATION" -p "scale:=$SCALE"
                  "${GAIT_ARG[@]}" -p "wait_for_subscribers:=$((READERS + EXTRA_READERS))"
                  -p "fifo_priority:=$RT_PRIORITY" -p "clock_every:=$CLOCK_EVERY")
    CONTROLLER_SETS=(-p use_sim_time:=true -p "wait_for_subscribers:=$READERS" "${WATCHDOG[@]}"
                     -p "fifo_priority:=$RT_PRIORITY")
    # Composed, the reference node two below the loop (its observers and executor are one below):
    # at normal priority it fell behind the rig's loop, and samples went without their
    # references. (Distributed it stays at normal priority: not measured there.)
    local reference_priority=0
    [[ "$TOPOLOGY" == composed ]] && (( RT_PRIORITY > 2 )) && reference_priority=$((RT_PRIORITY - 2))
    REFERENCE_ARGS+=(-p "fifo_priority:=$reference_priority")
}
per_node() {  # per_node FLAG -p a:=1 ...: the same as FLAG a=1 ... (python -m control_loop's options)
    local flag="$1"; shift
    PER_NODE=()
    while [[ $# -gt 0 ]]; do
        [[ "$1" == -p ]] && PER_NODE+=("$flag" "${2/:=/=}")
        shift 2
    done
}
REFERENCE_ARGS=(--ros-args "${COMMON[@]}" -p use_sim_time:=true "${GAIT_ARG[@]}" -p "duration_s:=$DURATION"
                -p wait_for_subscribers:=2)
# The recorder stays at normal priority: at SCHED_FIFO it starved the reference node.
# The trial's settings go into the bag's metadata.yaml custom_data, for offline analysis;
# a file as its name and content hash (key_sha256), never this machine's path.
file_data() { echo "$1=$(basename "$2");$1_sha256=$(sha256sum < "$2" | cut -d' ' -f1)"; }
TRIAL_DATA="scale=$SCALE;duration_s=$DURATION;rate_hz=$RATE;mode=$MODE;topology=$TOPOLOGY;$(file_data params "$PARAMS");clock_every=$CLOCK_EVERY"
[[ -n "$LOOP_CPU" ]] && TRIAL_DATA+=";loop_cpu=$LOOP_CPU"
if [[ "$PLANT" == sim || "$PLANT" == hardware ]]; then TRIAL_DATA+=";plant=$PLANT"
else TRIAL_DATA+=";$(file_data plant "${PLANT_CMD[0]}")"; fi
[[ -n "$GAIT" ]] && TRIAL_DATA+=";$(file_data gait "$GAIT")"
[[ -n "$GAIT_PERIOD" ]] && TRIAL_DATA+=";gait_period_s=$GAIT_PERIOD"
# The lockstep sim applies each command over its own sample's period, by construction.
[[ "$PLANT" == sim && "$MODE" == lockstep ]] && TRIAL_DATA+=";command_delay=0"

# The recorder is off the critical path (it drains a 1000-deep history): niced, it yields
# the cores to the plant and the controller whenever those wake (docs/ros_stack.md has the
# measurement). Only the recorder: the reference node feeds the controller's look-ahead.
BACKGROUND=()
(( BACKGROUND_NICE > 0 )) && BACKGROUND=(nice -n "$BACKGROUND_NICE")

NAMES=()
PIDS=()
start_node() {  # start_node NAME COMMAND...: own process group, log in $LOGS/NAME.log
    local name="$1"; shift
    "$@" >"$LOGS/$name.log" 2>&1 &
    NAMES+=("$name"); PIDS+=("$!")
}
pid_of() { local i; for i in "${!NAMES[@]}"; do [[ "${NAMES[$i]}" == "$1" ]] && echo "${PIDS[$i]}"; done; }
alive() { kill -0 "$1" 2>/dev/null; }

stop_node() {  # stop_node NAME [SECONDS]: SIGINT, then SIGTERM, then SIGKILL
    local pid; pid="$(pid_of "$1")"; local wait_s="${2:-5}"
    [[ -n "$pid" ]] || return 0
    alive "$pid" || { wait "$pid" 2>/dev/null; return 0; }
    kill -INT "$pid" 2>/dev/null
    local t=0
    while alive "$pid" && (( t < wait_s * 10 )); do sleep 0.1; t=$((t + 1)); done
    if alive "$pid"; then kill -TERM "$pid" 2>/dev/null; sleep 1; fi
    if alive "$pid"; then echo "launch.sh: $1 did not stop; killed" >&2; kill -KILL "$pid" 2>/dev/null; fi
    wait "$pid" 2>/dev/null
    return 0
}

REFUSED=()  # real-time settings the system refused, with why (one warning line names them all)
REFUSED_KEYS=()  # the same for the bag's metadata (no ':' or ';': the value is YAML in a key=value list)
hold_cpu_latency() {  # --cpu-latency: the kernel's request lives as long as its holder process
    [[ -n "$CPU_LATENCY" ]] || return 0
    # CPU_LATENCY_DEVICE: another device file (the tests use one that cannot be opened).
    start_node cpu_latency "$PY" -m stack_common.cpu_latency "$CPU_LATENCY" \
        --device "${CPU_LATENCY_DEVICE:-/dev/cpu_dma_latency}"
    local t=0
    while (( t < 300 )); do
        if grep -q "holding" "$LOGS/cpu_latency.log" 2>/dev/null; then
            echo "launch.sh: /dev/cpu_dma_latency held at $CPU_LATENCY us for the run"
            TRIAL_DATA+=";cpu_latency_us=$CPU_LATENCY"
            return 0
        fi
        alive "$(pid_of cpu_latency)" || break
        sleep 0.1; t=$((t + 1))
    done
    REFUSED+=("--cpu-latency $CPU_LATENCY ($(tail -n 1 "$LOGS/cpu_latency.log" | sed 's/^cpu_latency: //'))")
    REFUSED_KEYS+=("cpu_latency_us $CPU_LATENCY")
    stop_node cpu_latency 1
    unset 'NAMES[-1]' 'PIDS[-1]'
}
check_rt_priority() {  # --rt-priority: the nodes would only warn, so ask the kernel first
    (( RT_PRIORITY > 0 )) || return 0
    local why
    if why="$("$PY" -m stack_common.rt_thread "$RT_PRIORITY" 2>&1)"; then
        echo "launch.sh: SCHED_FIFO $RT_PRIORITY for the loop"
    else
        REFUSED+=("--rt-priority $RT_PRIORITY ($why)")
        REFUSED_KEYS+=("rt_priority $RT_PRIORITY")
        RT_PRIORITY=0
    fi
}
apply_rt_settings() {  # what was applied, and what was refused, go into the bag's metadata
    check_rt_priority
    hold_cpu_latency
    TRIAL_DATA+=";rt_priority=$RT_PRIORITY"
    (( ${#REFUSED[@]} )) || return 0
    local why keys
    printf -v why '%s; ' "${REFUSED[@]}"
    printf -v keys '%s, ' "${REFUSED_KEYS[@]}"
    echo "launch.sh: warning: real-time settings not applied, running without them: ${why%; }" >&2
    TRIAL_DATA+=";rt_refused=${keys%, }"
}

PROGRESS_PID=""
start_progress() {  # the progress line (stack_common/launch_progress.py): on a terminal only, not a node of the run
    [[ -t 1 ]] || return 0
    "${ON_REST[@]}" "$PY" -m stack_common.launch_progress --ros-args "${NS_ARGS[@]}" 2>"$LOGS/progress.log" &
    PROGRESS_PID=$!
}
stop_progress() {  # ends its line, so what follows starts on a fresh one
    [[ -n "$PROGRESS_PID" ]] || return 0
    kill -INT "$PROGRESS_PID" 2>/dev/null
    wait "$PROGRESS_PID" 2>/dev/null
    PROGRESS_PID=""
}
# --tf, --live: observers at SCHED_IDLE, below everything (the recorder must lose nothing,
# they may drop): at nice 19 a busy viewer still cost a lockstep bag 1950 samples once.
# Over UDP, not Fast DDS's shared memory: a writer delivering into a reader's shared-memory
# port takes that port's lock, and a reader's thread preempted while holding it (the fate
# of a SCHED_IDLE thread) can stall the loop's writers; a UDP datagram to a slow reader is
# dropped, never waited for. They read the streams once /clock shows the trial past
# sample 0 (start_on_clock).
OBSERVER=(env FASTDDS_BUILTIN_TRANSPORTS=UDPv4 chrt --idle 0)
command -v chrt >/dev/null 2>&1 || OBSERVER=(env FASTDDS_BUILTIN_TRANSPORTS=UDPv4 nice -n 19)
start_observers() {
    if (( TF )); then
        start_node leg_description "${ON_REST[@]}" "${OBSERVER[@]}" "$PY" -m leg_description --ros-args "${NS_ARGS[@]}" \
            -p start_on_clock:=true -p use_sim_time:=true
    fi
    (( LIVE )) || return 0
    # shellcheck disable=SC2086  # LIVE_VIEW_ARGS (extra -p flags, e.g. max_rate_hz) is split on purpose
    start_node live_view "${ON_REST[@]}" "${OBSERVER[@]}" "$PY" -m live_view --ros-args "${NS_ARGS[@]}" -p "port:=$LIVE_PORT" \
        -p start_on_clock:=true ${LIVE_VIEW_ARGS:-}
    local url="" t=0
    while (( t < 600 )) && [[ -z "$url" ]]; do
        url="$(grep -m1 -o 'ws://[0-9.]*:[0-9]*' "$LOGS/live_view.log" 2>/dev/null)"
        [[ -n "$url" ]] || { alive "$(pid_of live_view)" || break; sleep 0.1; t=$((t + 1)); }
    done
    if [[ -z "$url" ]]; then
        echo "launch.sh: error: the live view did not start; its log:" >&2
        tail -n 25 "$LOGS/live_view.log" >&2
        return 1
    fi
    echo "launch.sh: live view at $url (Foxglove: Open connection, Foxglove WebSocket; layout:" \
         "$("$PY" -m prosthesis_core.data_files foxglove/prosthesis_leg.json))"
}

STOPPING=0
stop_all() {  # the recorder last: it drains what the others sent, then finalises the bag
    (( STOPPING )) && return
    STOPPING=1
    stop_progress
    local name
    for name in "${NAMES[@]}"; do [[ "$name" == recorder ]] || stop_node "$name" 5; done
    stop_node recorder 20
}

# Bash cannot trap a signal ignored when it started: a background job of a script (`cmd &`
# without job control) inherits SIGINT ignored, and SIGINT then does not stop the stack.
[[ "$(trap -p INT)" == "trap -- '' SIGINT" ]] \
    && echo "launch.sh: warning: started with SIGINT ignored (a background job of a script?):" \
            "SIGINT and Ctrl-C will not stop the stack; SIGTERM will" >&2
INTERRUPTED=0
trap 'INTERRUPTED=1' INT TERM
# A closed stdout (the caller died) must not kill the script before it stops its nodes, and
# however it ends, no node outlives it.
trap '' PIPE
trap 'stop_all' EXIT

[[ "$PLANT" == hardware ]] && (( ! PARAMS_SET )) \
    && echo "launch.sh: --plant hardware: the delay-tolerant gains $PARAMS, p̂ bounded (the paper's: --params ros2_ws/config/paper_gains.yaml)"
echo "launch.sh: $MODE, plant $PLANT, $TOPOLOGY, ${DURATION} s, scale $SCALE, params $PARAMS, domain $DOMAIN_ID${NAMESPACE:+, namespace $NAMESPACE}"
echo "launch.sh: bag $BAG, logs $LOGS"
echo "launch.sh: gait: $GAIT_INFO"
apply_rt_settings
[[ -n "$LOOP_CPU" ]] && echo "launch.sh: the loop on CPU $LOOP_CPU, the rest of the stack on $REST_CPUS"
plant_params
start_observers || { stop_all; exit 1; }
RECORDER_ARGS=(--ros-args "${NS_ARGS[@]}" -p "bag:=$BAG" -p "custom_data:=$TRIAL_DATA")
if [[ "$TOPOLOGY" == single-process ]]; then
    start_node composed "$PY" -m stack_common.compose --mode "$MODE" --duration "$DURATION" --scale "$SCALE" \
        --params "$PARAMS" --bag "$BAG" --clock-every "$CLOCK_EVERY" ${GAIT:+--gait "$GAIT"} \
        ${NAMESPACE:+--namespace "$NAMESPACE"} ${GAIT_PERIOD:+--gait-period "$GAIT_PERIOD"} \
        --custom-data "$TRIAL_DATA"
    PLANT_NAME=composed
else
    start_node recorder "${ON_REST[@]}" "${BACKGROUND[@]}" "$PY" -m recorder "${RECORDER_ARGS[@]}"
    start_node reference_node "${ON_REST[@]}" "$PY" -m reference_node "${REFERENCE_ARGS[@]}"
    if [[ "$PLANT" == hardware ]]; then start_rig || { stop_all; exit 1; }; fi
    if [[ "$TOPOLOGY" == composed ]]; then
        # The plant and the controller in one process (control_loop), each node's parameters its
        # own; CONTROL_LOOP_ARGS: the process's options (the benchmarks' thread-layout runs).
        # The composed bridge's process keeps the bridge's name (its log, its error line).
        PLANT_NAME=control_loop
        LOOP_FLAG=--sim
        [[ "$PLANT" == hardware ]] && PLANT_NAME=hardware_bridge && LOOP_FLAG=--bridge
        per_node "$LOOP_FLAG" "${PLANT_PARAMS[@]}"; LOOP_PLANT=("${PER_NODE[@]}")
        per_node --controller "${CONTROLLER_SETS[@]}"; LOOP_CONTROLLER=("${PER_NODE[@]}")
        # shellcheck disable=SC2086  # CONTROL_LOOP_ARGS is split into flags on purpose
        start_node "$PLANT_NAME" "$PY" -m control_loop --plant "$PLANT" ${LOOP_CPU:+--loop-cpu "$LOOP_CPU"} \
            ${CONTROL_LOOP_ARGS:-} "${LOOP_PLANT[@]}" \
            "${LOOP_CONTROLLER[@]}" --ros-args "${NS_ARGS[@]}" --params-file "$CONTROLLER_PARAMS"
    else
        start_node controller_node "$PY" -m controller_node --ros-args "${NS_ARGS[@]}" \
            --params-file "$CONTROLLER_PARAMS" "${CONTROLLER_SETS[@]}"
        PLANT_NAME=plant
        [[ "$PLANT" == sim ]] && PLANT_NAME=sim_node
        [[ "$PLANT" == hardware ]] && PLANT_NAME=hardware_bridge
        start_node "$PLANT_NAME" "${PLANT_CMD[@]}" --ros-args "${NS_ARGS[@]}" "${PLANT_PARAMS[@]}"
    fi
fi

start_progress  # after the last line the start-up prints, before the trial's first second
# --- wait: the plant ends the run; any other node ending first is a failure ------------------------
STATUS=0
FAILED=""
while (( ! INTERRUPTED )); do
    for i in "${!NAMES[@]}"; do
        if ! alive "${PIDS[$i]}"; then
            wait "${PIDS[$i]}"; code=$?
            if [[ "${NAMES[$i]}" == "$PLANT_NAME" && $code -eq 0 ]]; then
                break 2
            fi
            FAILED="${NAMES[$i]}"; STATUS=1
            stop_progress
            echo "launch.sh: error: $FAILED exited with status $code before the run ended; its log:" >&2
            tail -n 25 "$LOGS/$FAILED.log" >&2
            # A plant that ended the run itself says why in one line (e.g. a latch before sample 1).
            reason="$(grep -m1 -h "^$FAILED: error: " "$LOGS/$FAILED.log" 2>/dev/null)"
            [[ -n "$reason" ]] && echo "launch.sh: the run ended: ${reason#"$FAILED: error: "}" >&2
            break 2
        fi
    done
    sleep 0.1
done
stop_progress
(( INTERRUPTED )) && { echo "launch.sh: interrupted, stopping all nodes" >&2; STATUS=130; }
stop_all
trap - INT TERM
rig_report

RECORDER_LOG="$LOGS/recorder.log"
[[ "$TOPOLOGY" == single-process ]] && RECORDER_LOG="$LOGS/composed.log"
if [[ -f "$BAG/metadata.yaml" ]] && ! grep -q "bag finalised" "$RECORDER_LOG" 2>/dev/null; then
    echo "launch.sh: error: the recorder did not finish the bag $BAG;" \
         "'$PY -m recorder repair $BAG' keeps every message it flushed" >&2
    STATUS=1
elif [[ -f "$BAG/metadata.yaml" ]]; then
    "$PY" -m recorder.summary "$BAG"; SUMMARY_STATUS=$?
    if (( SUMMARY_STATUS == 3 )); then
        echo "launch.sh: error: the lockstep bag is incomplete (above): it does not equal the offline run" >&2
        STATUS=1
    elif (( SUMMARY_STATUS == 4 )); then
        echo "launch.sh: error: the leg was not under its controller throughout (above: zero effort or a safety latch)" >&2
        STATUS=1
    elif (( SUMMARY_STATUS != 0 )); then
        echo "launch.sh: the bag could not be read back" >&2; STATUS=1
    fi
else
    echo "launch.sh: error: no finalised bag at $BAG (recorder log: $LOGS/recorder.log)" >&2
    [[ -f "$LOGS/recorder.log" ]] && tail -n 25 "$LOGS/recorder.log" >&2
    STATUS=1
fi
[[ -n "$FAILED" ]] && echo "launch.sh: FAILED: $FAILED died" >&2
exit "$STATUS"
