"""``python -m distmocap.runtime.forkserver PARENT_PID PRELOAD``: run a fork server."""

import sys

from .server import Server

sys.exit(Server(int(sys.argv[1]), sys.argv[2] == "1").serve())
