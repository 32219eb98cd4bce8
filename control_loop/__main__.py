"""`python -m control_loop [options] --ros-args ...`"""

import sys

from .process import main

sys.exit(main())
