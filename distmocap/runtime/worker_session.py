"""One coordinator's run on a `distmocap worker` (`Session`): its private folder, its fork
server and the steps of its setup, its nodes, its end."""

from __future__ import annotations

import os
import shutil
import tempfile
import time

from .forkserver import ForkServer
from .forkserver.notices import ServerHello, SetupAnswer
from .wire.workers import Exited, Ready, Setup, Spawned

__all__ = ["Session"]


class Session:
    """One coordinator's run on this worker.

    Parameters
    ----------
    ident : bytes, the coordinator's routing id on the worker's ROUTER
    run : str, the run id of its hello
    setup_timeout_s : float, how long it may take to set the run up (beats do not extend it)

    Attributes
    ----------
    last_heard : float, monotonic time of its last message
    server : ForkServer or None, the run's fork server (from `set_up`)
    tmp : str or None, the run's private folder (mode 0700): rig, plan, ``ipc/``
    pids : set of int, its nodes' processes alive here
    live : int, spawns accepted whose exit was not reported yet
    setting_up : dict or None, the setup's next step while its fork server starts
    heartbeat_interval_s, coordinator_timeout_s : float, the run's own once it is set up
    setup_by : float, monotonic time by which it must be set up
    next_beat : float, monotonic time of the worker's next beat to it
    """

    def __init__(self, ident: bytes, run: str, setup_timeout_s: float):
        self.ident = ident
        self.run = run
        self.last_heard = time.monotonic()
        self.server: ForkServer | None = None
        self.tmp: str | None = None
        self.pids: set = set()
        self.live = 0
        self.setting_up: dict | None = None
        self.heartbeat_interval_s = 0.25
        self.coordinator_timeout_s = setup_timeout_s
        self.setup_by = self.last_heard + setup_timeout_s
        self.next_beat = 0.0

    @property
    def ipc_folder(self) -> str | None:
        """Where the run's nodes may bind ipc endpoints."""
        return None if self.tmp is None else os.path.join(self.tmp, "ipc")

    def set_up(self, msg: Setup, program: dict, start_timeout_s: float) -> None:
        """Write the run's rig and plan into its private folder and launch its fork server,
        without waiting for it (`advance` takes it through hello and setup); NodeFailed or
        OSError if that fails."""
        self.tmp = tempfile.mkdtemp(prefix="dmc-worker-")  # 0700: this user only
        os.mkdir(self.ipc_folder, 0o700)
        rig_path = plan_path = None
        if msg.rig:
            rig_path = os.path.join(self.tmp, "rig.npz")
            with open(rig_path, "wb") as fh:
                fh.write(msg.rig)
        if msg.plan:
            plan_path = os.path.join(self.tmp, "plan.json")
            with open(plan_path, "wb") as fh:
                fh.write(msg.plan)
        self.server = ForkServer(msg.preload_kernels, start_timeout_s).launch()
        self.setting_up = {"step": ServerHello, "files": (rig_path, plan_path, program),
                           "wait": self.server.waiting(start_timeout_s),
                           "start_timeout_s": start_timeout_s,
                           "heartbeat_interval_s": msg.heartbeat_interval_s,  # bounded (schema)
                           "coordinator_timeout_s": msg.coordinator_timeout_s}

    def advance(self, secret_key) -> Ready | None:
        """One step of the setup, when the fork server has answered: its hello -> the run's
        files (and this worker's key file, `secret_key`) -> its setup answer. Returns the
        `Ready` for the coordinator when the run is set up, else None; NodeFailed or OSError
        when the setup failed."""
        step = self.setting_up
        note = self.server.poll_for(step["step"], step["wait"])
        if note is None:
            return None
        if step["step"] is ServerHello:
            self.server.took_hello(note)
            self.server.send_setup_files(*step["files"], secret_key)
            step["step"] = SetupAnswer
            step["wait"] = self.server.waiting(step["start_timeout_s"])
            return None
        self.server.check_setup(note, step["files"][2])
        self.setting_up = None
        self.heartbeat_interval_s = step["heartbeat_interval_s"]
        self.coordinator_timeout_s = step["coordinator_timeout_s"]
        self.last_heard = time.monotonic()
        hello = self.server.hello
        return Ready(True, preload_s=float(hello.get("preload_s", 0.0)),
                     warm_s=float(hello.get("warm_s", 0.0)))

    def took(self, note: Spawned | Exited) -> None:
        """Count a node notice of its fork server (before it is forwarded)."""
        if isinstance(note, Spawned):
            self.pids.add(note.pid)
        else:
            self.pids.discard(note.pid)
            self.live = max(0, self.live - 1)

    def end(self) -> dict:
        """Close its fork server (which kills what is left) and remove its folder; returns the
        server's resource use (cpu_user_s, cpu_sys_s, maxrss_kb) for the coordinator's bye."""
        bye = {}
        if self.server is not None:
            self.server.close(timeout_s=5.0)
            bye = {k: self.server.bye[k] for k in ("cpu_user_s", "cpu_sys_s", "maxrss_kb")
                   if k in self.server.bye}
        if self.tmp is not None:
            shutil.rmtree(self.tmp, ignore_errors=True)
        return bye
