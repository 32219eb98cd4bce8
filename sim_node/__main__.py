"""`python -m sim_node --ros-args ...`"""

import sys

from .node import main

sys.exit(main())
