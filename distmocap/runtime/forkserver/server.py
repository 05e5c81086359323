"""The fork server process itself (``python -m distmocap.runtime.forkserver``): it preloads
everything, reads its commands (`notices`) and forks, reaps and reports the nodes."""

from __future__ import annotations

import ctypes
import gc
import logging
import os
import select
import signal
import sys
import time
import traceback

from ..preload import kernel_cache_missing, rig_from_npz, warm_kernels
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
    line_of,
    message_of_line,
)

__all__ = ["Server", "set_parent_death_signal"]

logger = logging.getLogger(__name__)

_PR_SET_PDEATHSIG = 1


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


class Server:
    """The fork server's loop (see the package docstring).

    Parameters
    ----------
    parent_pid : int, the coordinator's (or worker's) pid: the server ends when it is gone
    preload_kernels : bool, import and warm the compiled reconstruction kernels first
    """

    def __init__(self, parent_pid: int, preload_kernels: bool):
        self.parent_pid = parent_pid
        self.preload_kernels = preload_kernels
        self.children: dict = {}  # pid -> node id
        self.program = None
        self.keys = None
        self.rig = None
        self.plan = None

    def write(self, msg) -> None:
        """Send one notice on the pipe (waits while the pipe is full)."""
        data = line_of(msg)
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

        from .. import node as _node  # noqa: F401
        from .. import wire

        if self.preload_kernels:
            self.write(Warming(os.getpid(), kernel_cache_missing()))
        warm_s = warm_kernels() if self.preload_kernels else 0.0
        self.alive_r, self.alive_w = os.pipe()
        self.wake_r, self.wake_w = os.pipe()
        os.set_blocking(self.wake_r, False)
        os.set_blocking(self.wake_w, False)
        signal.set_wakeup_fd(self.wake_w)
        signal.signal(signal.SIGCHLD, lambda signum, frame: None)
        self.write(ServerHello(os.getpid(), time.perf_counter() - t0, warm_s,
                               wire.PROTOCOL.decode("ascii", "replace")))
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
                            self._command(line)
        finally:
            self._kill_all()
        self.write(Bye(os.getpid(), **_rusage()))
        return 0

    def _command(self, line):
        try:
            cmd = message_of_line(line)
        except SchemaError as exc:
            self.write(CommandError(f"unreadable command: {exc}"))
            return
        if isinstance(cmd, SetupFiles):
            try:
                self._setup(cmd)
            except Exception as exc:  # reported to the coordinator, which names it
                self.write(SetupAnswer(False, f"{type(exc).__name__}: {exc}"))
                return
            self.write(SetupAnswer(True))
        elif isinstance(cmd, Spawn):
            self._spawn(cmd.spec)
        else:
            self.write(CommandError(f"{cmd.kind} is not a command"))

    def _setup(self, cmd: SetupFiles):
        from ...plan.tree import Plan
        from ..node import ProgramRef

        self.rig = rig_from_npz(cmd.rig) if cmd.rig else None
        self.plan = Plan.read(cmd.plan) if cmd.plan else None
        self.program = ProgramRef.from_dict(cmd.program).build()
        if cmd.secret_key:  # this host's key pair (read here: secrets never travel)
            from ..keys import load_secret

            self.keys = load_secret(cmd.secret_key, "secret_key")
        prepare = getattr(self.program, "prepare", None)
        if prepare is not None:
            prepare(self.rig, self.plan)
        gc.collect()
        gc.freeze()  # what the server holds now is shared by the nodes: keep GC off its pages

    def _spawn(self, spec_dict):
        from ..node import NodeProcess, NodeSpec

        place = spec_dict.get("place")
        node = place.get("id", -1) if isinstance(place, dict) else -1
        node = node if type(node) is int and 0 <= node < 2 ** 31 else -1
        if self.program is None:
            self.write(Exited(node, 0, 1, "spawn before setup"))
            return
        try:
            spec = NodeSpec.from_dict(spec_dict, self.rig, self.plan, self.keys)
        except ValueError as exc:
            self.write(Exited(node, 0, 1, str(exc)))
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
        self.write(Spawned(node, pid, spec.attempt))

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
                self.write(Exited(node, pid, os.waitstatus_to_exitcode(status)))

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
                    self.write(Exited(node, pid, os.waitstatus_to_exitcode(status)))
                except SystemExit:
                    pass


def _raise_exit(signum, frame):
    raise SystemExit(0)


def _rusage() -> dict:
    import resource

    ru = resource.getrusage(resource.RUSAGE_SELF)
    return {"cpu_user_s": ru.ru_utime, "cpu_sys_s": ru.ru_stime, "maxrss_kb": ru.ru_maxrss}
