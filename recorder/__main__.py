"""`python -m recorder --ros-args ...`"""

import sys

from .node import main

sys.exit(main())
