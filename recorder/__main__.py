"""`python -m recorder --ros-args ...` (the node) or `python -m recorder repair BAG`."""

import sys

if sys.argv[1:2] == ["repair"]:
    from .repair import main as repair_main

    sys.exit(repair_main(sys.argv[2:]))

from .node import main

sys.exit(main())
