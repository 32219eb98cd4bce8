#!/usr/bin/env bash
# The paper's robustness study through the ROS stack: the plant's uncertain parameters
# scaled by 1.0, 0.7 and 1.3, one lockstep run each via launch.sh, three bags, then
# Table II in three columns with each cost's change against nominal, beside the paper's,
# and the overlaid Figs. 5-10 (python -m analysis robustness).
#
#   ros2_ws/robustness.sh [--gains FILE.yaml] [--out DIR] [--duration S] [--domain-id N]
#
# --gains     controller parameter file (ros__parameters), passed to launch.sh --params;
#             default: the paper's gains
# --out       where bags/, robustness.md and the figures go (default bags/robustness)
# --duration  trial length in s (default 4, the paper's)
# --domain-id ROS domain id for the runs (default $ROS_DOMAIN_ID or 0)
#
# A run that diverges is a result, not a failure: it is reported in robustness.md with
# when and which state. Exit status: 0 study written, 1 a run left no bag, 2 bad flags.
set -euo pipefail

here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
repo="$(dirname "$here")"
python="${PYTHON:-$repo/.venv/bin/python}"
[[ -x "$python" ]] || python="python3"

usage() { sed -n '7,13p' "$0" | sed 's/^# \{0,1\}//' >&2; }
die() { echo "robustness.sh: $*" >&2; usage; exit 2; }

gains=""
out="$repo/bags/robustness"
duration="4"
domain="${ROS_DOMAIN_ID:-0}"
while [[ $# -gt 0 ]]; do
    case "$1" in
        --gains) [[ $# -ge 2 ]] || die "--gains needs a file"; gains="$2"; shift 2 ;;
        --out) [[ $# -ge 2 ]] || die "--out needs a directory"; out="$2"; shift 2 ;;
        --duration) [[ $# -ge 2 ]] || die "--duration needs seconds"; duration="$2"; shift 2 ;;
        --domain-id) [[ $# -ge 2 ]] || die "--domain-id needs a number"; domain="$2"; shift 2 ;;
        -h|--help) usage; exit 0 ;;
        *) die "unknown argument '$1'" ;;
    esac
done

gains_given="$gains"
out_given="$out"
if [[ -n "$gains" ]]; then
    [[ -f "$gains" ]] || die "--gains $gains: no such file"
    gains="$(cd "$(dirname "$gains")" && pwd)/$(basename "$gains")"
    "$python" -c 'import sys; from prosthesis_core.gains_file import load_parameters, ParameterFileError
try:
    load_parameters(sys.argv[1])
except ParameterFileError as exc:
    sys.exit(str(exc))' "$gains" || die "--gains: not a usable parameter file"
fi
{ [[ "$duration" =~ ^[0-9]*\.?[0-9]+$ ]] && awk -v d="$duration" 'BEGIN{exit !(d > 0)}'; } \
    || die "--duration '$duration' must be a number > 0"
{ [[ "$domain" =~ ^[0-9]+$ ]] && (( domain <= 232 )); } || die "--domain-id '$domain' must be 0..232"
[[ -e "$out" && ! -d "$out" ]] && die "--out $out exists and is not a directory"
[[ -x "$here/launch.sh" ]] || { echo "robustness.sh: $here/launch.sh is missing" >&2; exit 1; }

# On a terminal, a progress line while each run goes (its log holds the run's output).
progress_pid=""
start_progress() {  # start_progress TEXT: "TEXT, N s" redrawn every second until stop_progress
    [[ -t 2 ]] || return 0
    local text="$1" start=$SECONDS
    ( while :; do printf '\r%s, %d s\033[K' "$text" $((SECONDS - start)) >&2; sleep 1; done ) &
    progress_pid=$!
}
stop_progress() {
    [[ -n "$progress_pid" ]] || return 0
    kill "$progress_pid" 2>/dev/null; wait "$progress_pid" 2>/dev/null || true
    progress_pid=""
    printf '\r\033[K' >&2
}
trap stop_progress EXIT

mkdir -p "$out/bags" "$out/logs"
out="$(cd "$out" && pwd)"
bags=()
run=0
for scale in 1.0 0.7 1.3; do
    run=$((run + 1))
    bag="$out/bags/scale_$scale"
    log="$out/logs/scale_$scale.log"
    rm -rf "$bag"
    cmd=("$here/launch.sh" --duration "$duration" --mode lockstep --scale "$scale"
         --bag "$bag" --domain-id "$domain")
    [[ -n "$gains" ]] && cmd+=(--params "$gains")
    echo "robustness.sh: scale $scale: ${cmd[*]}" >&2
    status=0
    bar="###---"
    start_progress "robustness.sh [${bar:3-run:3}] run $run/3, scale $scale, ${duration} s trial"
    "${cmd[@]}" >"$log" 2>&1 || status=$?
    stop_progress
    if [[ ! -e "$bag" ]]; then
        echo "robustness.sh: the run at scale $scale left no bag (launch.sh exit $status); see $log" >&2
        tail -n 20 "$log" >&2 || true
        exit 1
    fi
    (( status == 0 )) || echo "robustness.sh: launch.sh exited $status at scale $scale (bag kept; see $log)" >&2
    bags+=("$bag")
done

made_with="ros2_ws/robustness.sh${gains_given:+ --gains $gains_given} --out $out_given"
[[ "$duration" == 4 ]] || made_with+=" --duration $duration"
cd "$repo"
"$python" -m analysis robustness "${bags[@]}" --out "$out" --made-with "$made_with"
echo "robustness.sh: wrote $out/robustness.md" >&2
