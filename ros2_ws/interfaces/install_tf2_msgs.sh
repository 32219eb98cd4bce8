#!/usr/bin/env bash
# Build tf2_msgs (TFMessage only, see tf2_msgs/package.xml) and install it into a venv whose
# ROS 2 comes from PyPI wheels: libraries into VENV/lib (on the wheels' library path),
# the Python package into its site-packages, the .msg and type hash into VENV/share.
#
#   ros2_ws/interfaces/install_tf2_msgs.sh VENV
set -euo pipefail
VENV="$(cd "${1:?usage: install_tf2_msgs.sh VENV}" && pwd)"
HERE="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
BUILD="$(mktemp -d "${TMPDIR:-/tmp}/tf2_msgs_build.XXXXXX")"
trap 'rm -rf "$BUILD"' EXIT
export PATH="$VENV/bin:$PATH" AMENT_PREFIX_PATH="$VENV" CMAKE_PREFIX_PATH="$VENV"
cmake -S "$HERE/tf2_msgs" -B "$BUILD" -DCMAKE_INSTALL_PREFIX="$VENV" -DPython3_EXECUTABLE="$VENV/bin/python" \
      -DBUILD_TESTING=OFF -DCMAKE_BUILD_TYPE=Release >"$BUILD/configure.log" 2>&1 \
    || { cat "$BUILD/configure.log" >&2; exit 1; }
cmake --build "$BUILD" -j 2 >"$BUILD/build.log" 2>&1 || { tail -n 40 "$BUILD/build.log" >&2; exit 1; }
cmake --install "$BUILD" >/dev/null
"$VENV/bin/python" -c 'import tf2_msgs.msg' || { echo "install_tf2_msgs.sh: installed, but it does not import" >&2; exit 1; }
echo "install_tf2_msgs.sh: tf2_msgs installed into $VENV"
