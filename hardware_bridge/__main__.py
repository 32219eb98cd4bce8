"""``python -m hardware_bridge --ros-args -p rig_host:=HOST -p rig_port:=PORT``."""

import sys

from .node import main

if __name__ == "__main__":
    sys.exit(main())
