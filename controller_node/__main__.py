"""``python -m controller_node``: the command line (:mod:`controller_node.cli.main`)."""

import sys

from controller_node.cli.main import main

if __name__ == "__main__":
    sys.exit(main())
