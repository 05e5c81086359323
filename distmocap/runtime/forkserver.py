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

Protocol (JSON lines; the command pipe is the server's stdin, notices come on its stdout):
``{"op": "setup", "rig": path.npz, "plan": path.json, "program": {"name", "params"},
"secret_key": path or null}`` -> ``{"setup": ...}``;
``{"op": "spawn", "spec": {...}}`` -> ``{"spawned": node, "pid": pid}``; whenever a node exits:
``{"exit": node, "pid": pid, "returncode": rc}`` (negative: killed by signal -rc); on end-of-file
the server kills what is left and says ``{"bye": pid, "cpu_s": ...}``.
"""

from __future__ import annotations

import ctypes
import gc
import json
import logging
import os
import select
import signal
import subprocess
import sys
import tempfile
import time
import traceback

from ..errors import NodeFailed
from .liveness import NodeLiveness, read_proc_sample
from .preload import (COMPILING_NOTICE, kernel_cache_missing, rig_from_npz,  # noqa: F401
                      rig_to_npz, warm_kernels)
from .spawner import notice_of

__all__ = [
    "ForkServer",
    "exit_text",
    "rig_from_npz",
    "rig_to_npz",
    "set_parent_death_signal",
    "warm_kernels",
]

logger = logging.getLogger(__name__)
status = logging.getLogger("distmocap.status")
"""What a user waits for (shown by the command line; silent for library users)."""

STARTUP_LIMIT_S = 900.0
"""Longest start-up (and setup) of a fork server that keeps working, seconds."""
WARM_NOTICE_S = 20.0
"""Where the server cannot tell whether the kernels are cached: warming longer than this is a
compile (loading cached kernels takes about a second, a few on a loaded machine), and the user
is told."""

_PR_SET_PDEATHSIG = 1
THREAD_ENV = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS",
              "VECLIB_MAXIMUM_THREADS")
"""Thread pools limited to one thread in the server (hundreds of node processes share the
cores: more threads per process only contend)."""


def set_parent_death_signal(sig: int = signal.SIGKILL) -> bool:
    """Ask the kernel to send `sig` to this process when its parent dies (Linux only).

    Returns True when it was set.
    """
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        return libc.prctl(_PR_SET_PDEATHSIG, int(sig), 0, 0, 0) == 0
    except (OSError, AttributeError):
        return False


def exit_text(returncode) -> str:
    """How a process ended, from its exit status (negative: killed by signal -status)."""
    if returncode is None:
        return "is gone"
    if returncode < 0:
        try:
            name = signal.Signals(-returncode).name
        except ValueError:
            name = f"signal {-returncode}"
        return f"was killed by {name}"
    return f"exited with status {returncode}"


class _Server:
    def __init__(self, parent_pid: int, preload_kernels: bool):
        self.parent_pid = parent_pid
        self.preload_kernels = preload_kernels
        self.children: dict = {}
        self.program = None
        self.keys = None
        self.rig = None
        self.plan = None

    def write(self, obj):
        data = (json.dumps(obj) + "\n").encode()
        while data:
            try:
                n = os.write(self.out_fd, data)
            except BlockingIOError:
                select.select([], [self.out_fd], [], 1.0)
                continue
            except OSError:  # the coordinator is gone
                raise SystemExit(0) from None
            data = data[n:]

    def serve(self) -> int:
        set_parent_death_signal(signal.SIGKILL)
        if os.getppid() != self.parent_pid:
            return 0  # the coordinator died before the death signal was armed
        self.cmd_fd = os.dup(0)
        self.out_fd = os.dup(1)
        devnull = os.open(os.devnull, os.O_RDWR)
        os.dup2(devnull, 0)
        os.dup2(devnull, 1)
        os.close(devnull)
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        signal.signal(signal.SIGTERM, _raise_exit)
        t0 = time.perf_counter()
        import zmq  # noqa: F401  (preloaded for the nodes; no context here)

        from . import node as _node  # noqa: F401
        from . import wire

        if self.preload_kernels:
            self.write({"warming": os.getpid(), "cold": kernel_cache_missing()})
        warm_s = warm_kernels() if self.preload_kernels else 0.0
        self.alive_r, self.alive_w = os.pipe()
        self.wake_r, self.wake_w = os.pipe()
        os.set_blocking(self.wake_r, False)
        os.set_blocking(self.wake_w, False)
        signal.set_wakeup_fd(self.wake_w)
        signal.signal(signal.SIGCHLD, lambda signum, frame: None)
        self.write({"hello": os.getpid(), "preload_s": time.perf_counter() - t0,
                    "warm_s": warm_s, "protocol": wire.PROTOCOL.decode("ascii", "replace")})
        buf = b""
        try:
            while True:
                ready, _, _ = select.select([self.cmd_fd, self.wake_r], [], [], 1.0)
                if self.wake_r in ready:
                    try:
                        while os.read(self.wake_r, 4096):
                            pass
                    except BlockingIOError:
                        pass
                self._reap()
                if self.cmd_fd in ready:
                    data = os.read(self.cmd_fd, 1 << 16)
                    if not data:
                        break
                    buf += data
                    while b"\n" in buf:
                        line, buf = buf.split(b"\n", 1)
                        if line.strip():
                            self._command(json.loads(line))
        finally:
            self._kill_all()
        ru = _rusage()
        self.write({"bye": os.getpid(), **ru})
        return 0

    def _command(self, cmd):
        op = cmd.get("op")
        if op == "setup":
            try:
                self._setup(cmd)
            except Exception as exc:  # reported to the coordinator, which names it
                self.write({"setup": False, "error": f"{type(exc).__name__}: {exc}"})
                return
            self.write({"setup": True})
        elif op == "spawn":
            self._spawn(cmd["spec"])
        else:
            self.write({"error": f"unknown command {op!r}"})

    def _setup(self, cmd):
        from ..plan.tree import Plan
        from .node import ProgramRef

        self.rig = rig_from_npz(cmd["rig"]) if cmd.get("rig") else None
        self.plan = Plan.read(cmd["plan"]) if cmd.get("plan") else None
        self.program = ProgramRef.from_dict(cmd["program"]).build()
        if cmd.get("secret_key"):  # this host's key pair (read here: secrets never travel)
            from .keys import load_secret

            self.keys = load_secret(cmd["secret_key"], "secret_key")
        prepare = getattr(self.program, "prepare", None)
        if prepare is not None:
            prepare(self.rig, self.plan)
        gc.collect()
        gc.freeze()  # what the server holds now is shared by the nodes: keep GC off its pages

    def _spawn(self, spec_dict):
        from .node import NodeProcess, NodeSpec

        place = spec_dict.get("place") if isinstance(spec_dict, dict) else None
        node = place.get("id", -1) if isinstance(place, dict) else -1
        if self.program is None:
            self.write({"exit": node, "pid": 0, "returncode": 1,
                        "error": "spawn before setup"})
            return
        try:
            spec = NodeSpec.from_dict(spec_dict, self.rig, self.plan, self.keys)
        except ValueError as exc:
            self.write({"exit": node, "pid": 0, "returncode": 1, "error": str(exc)})
            return
        server_pid = os.getpid()
        pid = os.fork()
        if pid == 0:  # the node
            code = 1
            try:
                for fd in (self.cmd_fd, self.out_fd, self.wake_r, self.wake_w, self.alive_w):
                    os.close(fd)
                signal.set_wakeup_fd(-1)
                for sig in (signal.SIGCHLD, signal.SIGTERM, signal.SIGINT):
                    signal.signal(sig, signal.SIG_DFL)
                set_parent_death_signal(signal.SIGKILL)
                if os.getppid() != server_pid:
                    os._exit(3)
                if spec.config.node_nice:
                    os.nice(spec.config.node_nice)
                code = NodeProcess(spec, self.program, self.alive_r).run()
            except BaseException:
                traceback.print_exc()
            finally:
                os._exit(code)
        self.children[pid] = node
        self.write({"spawned": node, "pid": pid, "attempt": spec_dict.get("attempt", 0)})

    def _reap(self):
        while self.children:
            try:
                pid, status = os.waitpid(-1, os.WNOHANG)
            except ChildProcessError:
                return
            if pid == 0:
                return
            node = self.children.pop(pid, None)
            if node is not None:
                self.write({"exit": node, "pid": pid,
                            "returncode": os.waitstatus_to_exitcode(status)})

    def _kill_all(self):
        for pid in list(self.children):
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
        deadline = time.monotonic() + 5.0
        while self.children and time.monotonic() < deadline:
            try:
                pid, status = os.waitpid(-1, 0)
            except ChildProcessError:
                break
            node = self.children.pop(pid, None)
            if node is not None:
                try:
                    self.write({"exit": node, "pid": pid,
                                "returncode": os.waitstatus_to_exitcode(status)})
                except SystemExit:
                    pass


def _raise_exit(signum, frame):
    raise SystemExit(0)


def _rusage() -> dict:
    import resource

    ru = resource.getrusage(resource.RUSAGE_SELF)
    return {"cpu_user_s": ru.ru_utime, "cpu_sys_s": ru.ru_stime, "maxrss_kb": ru.ru_maxrss}


# ------------------------------------------------------------------------------------------------
# the client (in the coordinator)

class ForkServer:
    """Handle on a fork server process (see the module docstring).

    Parameters
    ----------
    preload_kernels : bool, import and warm the compiled reconstruction kernels
    start_timeout_s : float, time for the server to start and to answer setup
    """

    def __init__(self, preload_kernels: bool = True, start_timeout_s: float = 60.0):
        self.preload_kernels = preload_kernels
        self.start_timeout_s = start_timeout_s
        self.proc = None
        self.pid = None
        self.hello: dict = {}
        self.bye: dict = {}
        self._buf = b""
        self._queue: list = []
        self._warming_since: float | None = None
        self._cold: bool | None = None  # a reconstruction kernel had no cache yet
        self._said_compiling = False
        self.on_wait = None
        """Called while a command waits for room in the server's pipe (the server is busy
        forking): the coordinator keeps its nodes' heartbeats going meanwhile."""

    # -- process -----------------------------------------------------------------------------

    def start(self) -> ForkServer:
        """Start the server and wait for its hello."""
        self.launch()
        self.hello = self._wait_for("hello", self.start_timeout_s)
        return self

    def launch(self) -> ForkServer:
        """Start the server without waiting: its hello comes from `poll_for("hello")` (judged
        by `waiting(start_timeout_s)`)."""
        env = dict(os.environ)
        for name in THREAD_ENV:
            env[name] = "1"
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "distmocap.runtime.forkserver", str(os.getpid()),
             "1" if self.preload_kernels else "0"],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, env=env, close_fds=True,
            process_group=0)
        self.pid = self.proc.pid
        os.set_blocking(self.proc.stdout.fileno(), False)
        return self

    @property
    def pgid(self) -> int:
        return self.pid

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def fileno(self) -> int:
        """Readable when notices are waiting (for a poller)."""
        return self.proc.stdout.fileno()

    # -- commands ----------------------------------------------------------------------------

    def _send(self, obj):
        data = (json.dumps(obj) + "\n").encode()
        fd = self.proc.stdin.fileno()
        while data:
            _, writable, _ = select.select([], [fd], [], 1.0 if self.on_wait is None else 0.05)
            self._read()  # never both ends blocked on full pipes
            if not writable:
                if self.on_wait is not None:
                    self.on_wait()
                if not self.alive():
                    raise NodeFailed(f"the fork server (pid {self.pid}) died "
                                     f"(exit status {self.proc.returncode})")
                continue
            try:
                n = os.write(fd, data[:1 << 15])
            except BrokenPipeError:
                raise NodeFailed(f"the fork server (pid {self.pid}) died "
                                 f"(exit status {self.proc.poll()})") from None
            data = data[n:]

    def setup(self, rig, plan, program, secret_key=None) -> None:
        """Hand the run's rig, plan and program (a ProgramRef) to the server; `secret_key`,
        the key file of this host's CURVE pair when the run has keys."""
        with tempfile.TemporaryDirectory(prefix="dmc-setup-") as tmp:
            rig_path = plan_path = None
            if rig is not None:
                rig_path = os.path.join(tmp, "rig.npz")
                rig_to_npz(rig, rig_path)
            if plan is not None:
                plan_path = os.path.join(tmp, "plan.json")
                plan.write(plan_path)
            self.setup_files(rig_path, plan_path, program.to_dict(), secret_key)

    def setup_files(self, rig_path, plan_path, program: dict, secret_key=None) -> None:
        """`setup` from files: a rig saved by `rig_to_npz`, a plan JSON (either may be None), a
        program reference as a dict (``ProgramRef.to_dict``), this host's CURVE key file (or
        None)."""
        self.send_setup_files(rig_path, plan_path, program, secret_key)
        self.check_setup(self._wait_for("setup", self.start_timeout_s), program)

    def send_setup_files(self, rig_path, plan_path, program: dict, secret_key=None) -> None:
        """The command of `setup_files` without waiting: its answer comes from
        `poll_for("setup")` (then `check_setup`)."""
        self._send({"op": "setup", "rig": rig_path, "plan": plan_path, "program": program,
                    "secret_key": None if secret_key is None else str(secret_key)})

    @staticmethod
    def check_setup(reply: dict, program: dict) -> None:
        """Raise NodeFailed, naming the program, if the server's setup answer is a failure."""
        if not reply["setup"]:
            raise NodeFailed(f"the fork server cannot build program {program.get('name')}: "
                             f"{reply.get('error')}")

    def spawn(self, spec) -> None:
        """Ask for one node process (its pid comes as a ``spawned`` notice)."""
        self.spawn_dict(spec.to_dict())

    def spawn_dict(self, spec: dict) -> None:
        """`spawn` with the spec as a dict (``NodeSpec.to_dict``)."""
        self._send({"op": "spawn", "spec": spec})

    # -- what the coordinator asks of every host -------------------------------------------

    name = "local"
    clock_offset_ns = 0

    @property
    def pollable(self):
        """What a zmq.Poller watches for notices."""
        return self.fileno()

    def kill_node(self, pid: int) -> None:
        """SIGKILL one of this server's nodes."""
        try:
            os.kill(pid, signal.SIGKILL)
        except ProcessLookupError:
            pass

    def beat(self) -> None:
        """Nothing to do: the server watches its command pipe."""

    def node_verdict(self, live, pid, now) -> str | None:
        """A node of this machine that fell silent: the OS says whether it runs or gains CPU
        time (`NodeLiveness.verdict`)."""
        sample = read_proc_sample(pid) if pid else None
        if sample is None and pid:
            return None  # gone: its exit notice is on its way
        return live.verdict(now, sample)

    def death_text(self) -> str:
        """Why this host's nodes are gone (when not `alive`)."""
        rc = self.proc.returncode if self.proc is not None else None
        return f"the fork server (pid {self.pid}) {exit_text(rc)}: its nodes are gone"

    # -- notices -----------------------------------------------------------------------------

    def _read(self):
        if self.proc is None or self.proc.stdout.closed:
            return
        while True:
            try:
                data = os.read(self.proc.stdout.fileno(), 1 << 16)
            except BlockingIOError:
                break
            if not data:
                break
            self._buf += data
        while b"\n" in self._buf:
            line, self._buf = self._buf.split(b"\n", 1)
            if line.strip():
                note = json.loads(line)
                if "bye" in note:
                    self.bye = note
                self._queue.append(note)

    def raw_notices(self) -> list:
        """Notices received so far as the server wrote them (dicts: spawned, exit, bye...),
        oldest first; clears the queue (a worker forwards them as they are)."""
        self._read()
        out, self._queue = self._queue, []
        return out

    def notices(self) -> list:
        """Notices received so far, typed (`spawner.Spawned`, `Exited`, `Bye`), oldest first;
        clears the queue."""
        return [n for n in map(notice_of, self.raw_notices()) if n is not None]

    def _wait_for(self, key, timeout_s):
        """Wait for the notice `key` as long as the server works towards it (`poll_for`)."""
        wait = self.waiting(timeout_s)
        while True:
            note = self.poll_for(key, wait)
            if note is not None:
                return note
            select.select([self.fileno()], [], [], 0.5)

    @staticmethod
    def waiting(timeout_s: float) -> NodeLiveness:
        """The judge of one wait for the server (`poll_for`), started now: it fails when the
        server made no progress (neither ran nor gained CPU time) for `timeout_s`, or after
        `STARTUP_LIMIT_S` in all. A cold compile of the kernels takes 30-40 s on a quiet 2-core
        machine and minutes on a loaded one: a fixed limit failed a new user's first run."""
        return NodeLiveness(timeout_s, STARTUP_LIMIT_S, time.monotonic())

    def poll_for(self, key, wait: NodeLiveness) -> dict | None:
        """The notice holding `key` if it has come (taken from the queue), else None;
        NodeFailed if the server died first or `wait` (from `waiting`) judges it stuck."""
        self._read()
        for note in [note for note in self._queue if "warming" in note]:
            self._warming_since = time.monotonic()
            self._cold = note.get("cold")
            self._queue.remove(note)
        for i, note in enumerate(self._queue):
            if key in note:
                return self._queue.pop(i)
        if not self.alive():
            raise NodeFailed(f"the fork server (pid {self.pid}) exited with status "
                             f"{self.proc.returncode} before it answered {key!r}")
        now = time.monotonic()
        if not self._said_compiling and self._warming_since is not None and (
                self._cold or (self._cold is None and now - self._warming_since > WARM_NOTICE_S)):
            self._said_compiling = True
            status.info(COMPILING_NOTICE)
        if now - wait.last_seen > STARTUP_LIMIT_S:  # never heard: last_seen is the start
            raise NodeFailed(f"the fork server (pid {self.pid}) did not answer {key!r} "
                             f"within {STARTUP_LIMIT_S:g} s")
        why = wait.verdict(now, read_proc_sample(self.pid)) if wait.overdue(now) else None
        if why is not None:
            raise NodeFailed(f"the fork server (pid {self.pid}) did not answer {key!r}: it "
                             f"{why.removesuffix(' (killed)')}")
        return None

    # -- end ---------------------------------------------------------------------------------

    def close(self, timeout_s: float = 5.0) -> None:
        """Close the command pipe (the server kills what is left and exits), wait, and kill the
        whole process group if anything remains."""
        if self.proc is None:
            return
        try:
            self.proc.stdin.close()
        except OSError:
            pass
        deadline = time.monotonic() + timeout_s
        while self.proc.poll() is None and time.monotonic() < deadline:
            self._read()
            time.sleep(0.01)
        self._read()
        if self.proc.poll() is None:
            logger.warning("fork server (pid %d) did not exit within %.1f s: killing its group",
                           self.pid, timeout_s)
            _killpg(self.pgid)
            self.proc.wait(5.0)
        # stragglers of the group (a node that escaped its death signal): the group id cannot be
        # reused while any member lives, so this reaches only them
        _killpg(self.pgid)
        self.proc.stdout.close()
        self.proc = None

    def kill(self) -> None:
        """Kill the server and every node at once (the process group)."""
        if self.proc is not None and self.proc.poll() is None:
            _killpg(self.pgid)


def _killpg(pgid):
    try:
        os.killpg(pgid, signal.SIGKILL)
    except (ProcessLookupError, PermissionError):
        pass


if __name__ == "__main__":
    sys.exit(_Server(int(sys.argv[1]), sys.argv[2] == "1").serve())
