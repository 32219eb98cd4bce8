"""`python -m live_view --ros-args -p port:=8765`: the Foxglove live view (live_view.node)"""

import sys

from .node import main

sys.exit(main())
