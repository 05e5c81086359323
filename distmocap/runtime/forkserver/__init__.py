"""A fork server: one process, started once per run with everything preloaded, that forks nodes.

Starting a Python process that imports numpy, zmq, msgpack and distmocap (and loads the compiled
numba kernels) costs about a second; forking a process that already holds them costs about a
millisecond. So the coordinator starts *one* server (``python -m distmocap.runtime.forkserver``,
a fresh interpreter that holds no zmq context and no threads), hands it the run's rig, plan and
program once (`ForkServer.setup`), and asks it for one fork per node (`ForkServer.spawn`). A
forked node opens its own `zmq.Context` after the fork (never before: the server never creates
one) and gets nothing else but its `NodeSpec` and what the server preloaded.

Nobody outlives the coordinator:

- the server runs in its own process group (so that a Ctrl-C in the terminal reaches only the
  coordinator, which stops the nodes in order) and every node is in that group, so one
  ``killpg`` ends them all;
- on Linux the server asks for SIGKILL when its parent (the coordinator) dies, and every node
  asks for SIGKILL when the server dies (``prctl(PR_SET_PDEATHSIG)``);
- everywhere, the server exits (killing its nodes) when its command pipe closes, and every node
  watches a parent-alive pipe whose write end only the server holds: it reads end-of-file the
  moment the server is gone;
- and a node that hears nothing from its coordinator for ``coordinator_timeout_s`` exits.

Protocol: typed JSON lines (`notices`), commands on the server's stdin (``setup``, ``spawn``),
notices on its stdout (``hello``, ``setup_answer``, ``spawned``, ``exited`` whenever a node
exits, negative return code: killed by signal -rc; on end-of-file the server kills what is left
and says ``bye`` with its resource use).

The modules: `notices` (the pipe's commands and notices), `server` (the server process),
`client` (`ForkServer`, the handle the coordinator and the workers hold).
"""

from ..preload import rig_from_npz, rig_to_npz, warm_kernels
from ..spawner import exit_text
from .client import STARTUP_LIMIT_S, THREAD_ENV, WARM_NOTICE_S, ForkServer
from .server import set_parent_death_signal

__all__ = [
    "STARTUP_LIMIT_S",
    "THREAD_ENV",
    "WARM_NOTICE_S",
    "ForkServer",
    "exit_text",
    "rig_from_npz",
    "rig_to_npz",
    "set_parent_death_signal",
    "warm_kernels",
]
