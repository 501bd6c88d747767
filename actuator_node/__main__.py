"""``python -m actuator_node``: the command line (:mod:`actuator_node.cli`)."""

import sys

from actuator_node.cli import main

if __name__ == "__main__":
    sys.exit(main())
