"""The coordinator's (or a worker's) handle on its fork server: `ForkServer`."""

from __future__ import annotations

import logging
import os
import select
import signal
import subprocess
import sys
import tempfile
import time

from ...errors import NodeFailed
from ..liveness import NodeLiveness, read_proc_sample
from ..preload import COMPILING_NOTICE, rig_to_npz
from ..spawner import exit_text
from ..wire.messages import SchemaError
from .notices import (
    Bye,
    CommandError,
    Exited,
    ServerHello,
    SetupAnswer,
    SetupFiles,
    Spawn,
    Spawned,
    Warming,
    bye_record,
    line_of,
    message_of_line,
)

__all__ = ["STARTUP_LIMIT_S", "THREAD_ENV", "WARM_NOTICE_S", "ForkServer"]

logger = logging.getLogger("distmocap.runtime.forkserver")
status = logging.getLogger("distmocap.status")
"""What a user waits for (shown by the command line; silent for library users)."""

STARTUP_LIMIT_S = 900.0
"""Longest start-up (and setup) of a fork server that keeps working, seconds."""
WARM_NOTICE_S = 20.0
"""Where the server cannot tell whether the kernels are cached: warming longer than this is a
compile (loading cached kernels takes about a second, a few on a loaded machine), and the user
is told."""
THREAD_ENV = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS",
              "VECLIB_MAXIMUM_THREADS")
"""Thread pools limited to one thread in the server (hundreds of node processes share the
cores: more threads per process only contend)."""


class ForkServer:
    """Handle on a fork server process (see the package docstring).

    Parameters
    ----------
    preload_kernels : bool, import and warm the compiled reconstruction kernels
    start_timeout_s : float, time for the server to start and to answer setup

    Attributes
    ----------
    hello, bye : dict, the server's `ServerHello` and `Bye` as the run metrics record them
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
        self.took_hello(self._wait_for(ServerHello, self.start_timeout_s))
        return self

    def launch(self) -> ForkServer:
        """Start the server without waiting: its hello comes from `poll_for(ServerHello)`
        (judged by `waiting(start_timeout_s)`; then `took_hello`)."""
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

    def took_hello(self, hello: ServerHello) -> None:
        """Record the server's hello (`hello`)."""
        self.hello = hello.record()

    @property
    def pgid(self) -> int:
        return self.pid

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def fileno(self) -> int:
        """Readable when notices are waiting (for a poller)."""
        return self.proc.stdout.fileno()

    # -- commands ----------------------------------------------------------------------------

    def _send(self, msg):
        data = line_of(msg)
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
        self.check_setup(self._wait_for(SetupAnswer, self.start_timeout_s), program)

    def send_setup_files(self, rig_path, plan_path, program: dict, secret_key=None) -> None:
        """The command of `setup_files` without waiting: its answer comes from
        `poll_for(SetupAnswer)` (then `check_setup`)."""
        self._send(SetupFiles(program, rig_path, plan_path,
                              None if secret_key is None else str(secret_key)))

    @staticmethod
    def check_setup(answer: SetupAnswer, program: dict) -> None:
        """Raise NodeFailed, naming the program, if the server's setup answer is a failure."""
        if not answer.ok:
            raise NodeFailed(f"the fork server cannot build program {program.get('name')}: "
                             f"{answer.error}")

    def spawn(self, spec) -> None:
        """Ask for one node process (its pid comes as a `Spawned` notice)."""
        self.spawn_dict(spec.to_dict())

    def spawn_dict(self, spec: dict) -> None:
        """`spawn` with the spec as a dict (``NodeSpec.to_dict``)."""
        self._send(Spawn(spec))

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
            if not line.strip():
                continue
            try:
                note = message_of_line(line)
            except SchemaError as exc:  # the server is this install's own code: a bug
                logger.error("fork server (pid %s): unreadable notice: %s", self.pid, exc)
                continue
            if isinstance(note, Bye):
                self.bye = bye_record(note)
            elif isinstance(note, CommandError):
                logger.error("fork server (pid %s): %s", self.pid, note.error)
                continue
            self._queue.append(note)

    def notices(self) -> list:
        """The notices of its nodes received so far (`Spawned`, `Exited`, `Bye`), oldest first;
        clears them."""
        self._read()
        out = [n for n in self._queue if isinstance(n, (Spawned, Exited, Bye))]
        self._queue = [n for n in self._queue if not isinstance(n, (Spawned, Exited, Bye))]
        return out

    def _wait_for(self, cls, timeout_s):
        """Wait for the notice `cls` as long as the server works towards it (`poll_for`)."""
        wait = self.waiting(timeout_s)
        while True:
            note = self.poll_for(cls, wait)
            if note is not None:
                return note
            select.select([self.fileno()], [], [], 0.5)

    @staticmethod
    def waiting(timeout_s: float) -> NodeLiveness:
        """The judge of one wait for the server (`poll_for`), started now: it fails when the
        server made no progress (neither ran nor gained CPU time) for `timeout_s`, or after
        `STARTUP_LIMIT_S` in all. A cold compile of the kernels takes 2-3 minutes on a quiet
        2-core machine and several on a loaded one: a fixed limit failed a new user's first run."""
        return NodeLiveness(timeout_s, STARTUP_LIMIT_S, time.monotonic())

    def poll_for(self, cls, wait: NodeLiveness):
        """The first notice of class `cls` (`ServerHello`, `SetupAnswer`) if it has come (taken
        from the queue), else None; NodeFailed if the server died first or `wait` (from
        `waiting`) judges it stuck."""
        self._read()
        for note in [note for note in self._queue if isinstance(note, Warming)]:
            self._warming_since = time.monotonic()
            self._cold = note.cold
            self._queue.remove(note)
        for i, note in enumerate(self._queue):
            if isinstance(note, cls):
                return self._queue.pop(i)
        what = cls.kind
        if not self.alive():
            raise NodeFailed(f"the fork server (pid {self.pid}) exited with status "
                             f"{self.proc.returncode} before it answered {what!r}")
        now = time.monotonic()
        if not self._said_compiling and self._warming_since is not None and (
                self._cold or (self._cold is None and now - self._warming_since > WARM_NOTICE_S)):
            self._said_compiling = True
            status.info(COMPILING_NOTICE)
        if now - wait.last_seen > STARTUP_LIMIT_S:  # never heard: last_seen is the start
            raise NodeFailed(f"the fork server (pid {self.pid}) did not answer {what!r} "
                             f"within {STARTUP_LIMIT_S:g} s")
        why = wait.verdict(now, read_proc_sample(self.pid)) if wait.overdue(now) else None
        if why is not None:
            raise NodeFailed(f"the fork server (pid {self.pid}) did not answer {what!r}: it "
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
