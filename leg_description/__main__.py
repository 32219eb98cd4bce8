"""`python -m leg_description --ros-args ...`: /robot_description and TF (leg_description.node)"""

import sys

from .node import main

sys.exit(main())
