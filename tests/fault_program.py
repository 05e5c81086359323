"""Fault injection for the runtime's tests: the node program ``"fault"``.

Not product code: distmocap's registry takes it through its test hook
(`distmocap.runtime.node.programs.TEST_PROGRAMS_ENV`, set by tests/conftest.py), in the test
process and in every fork server and worker the tests start.
"""

import os
import signal
import time

import numpy as np

from distmocap.reconstruct.frame import Hypotheses
from distmocap.runtime import wire
from distmocap.runtime.node.programs import ProgramRef
from distmocap.runtime.node.spec import NodeSpec

FAULT_ACTIONS = ("raise", "sigkill", "sigstop", "exit", "sleep", "nan", "misframe")


class FaultProgram:
    """Fault injection around another program (tests): faults on one node, or on every node.

    Parameters
    ----------
    inner : str, registry name of the wrapped program (default ``"concat"``; not ``"fault"``)
    inner_params : dict, its params
    node : int or None, the node the faults apply to (None: every node)
    at_frame : int or None, the frame whose step triggers `action`
    action : one of "raise" (RuntimeError), "sigkill", "sigstop" (the node signals itself),
        "exit" (``os._exit(exit_code)``), "sleep" (`sleep_s` once), "nan" (the output's
        hypotheses get NaN coordinates), "misframe" (the output's hypotheses name a frame
        outside the batch: the parent rejects the message)
    sleep_s : float, duration of the "sleep" action
    slow_s : float, extra time of every step (a slow node)
    setup_delay_s : float, extra time of setup (a slow joiner)
    setup_error : str or None, setup raises RuntimeError(setup_error)
    protocol : str or None, the node speaks this protocol id (e.g. "DMC/2"): a version mismatch
    exit_code : int, for the "exit" action
    """

    def __init__(self, inner: str = "concat",
                 inner_params: dict | None = None, node: int | None = None,
                 at_frame: int | None = None, action: str = "raise", sleep_s: float = 0.0,
                 slow_s: float = 0.0, setup_delay_s: float = 0.0, setup_error: str | None = None,
                 protocol: str | None = None, exit_code: int = 7):
        if action not in FAULT_ACTIONS:
            raise ValueError(f"action must be one of {', '.join(FAULT_ACTIONS)}, got {action!r}")
        ref = ProgramRef(inner, inner_params or {})
        if ref.name == "fault":
            raise ValueError("a fault program cannot wrap another fault program")
        self.inner = ref.build()
        self.node = node
        self.at_frame = at_frame
        self.action = action
        self.sleep_s = float(sleep_s)
        self.slow_s = float(slow_s)
        self.setup_delay_s = float(setup_delay_s)
        self.setup_error = setup_error
        self.protocol = protocol
        self.exit_code = int(exit_code)

    def prepare(self, rig, plan):
        prepare = getattr(self.inner, "prepare", None)
        if prepare is not None:
            prepare(rig, plan)

    def _mine(self, node) -> bool:
        return self.node is None or node == self.node

    def setup(self, spec: NodeSpec):
        if self._mine(spec.node):
            if self.setup_delay_s:
                time.sleep(self.setup_delay_s)
            if self.setup_error is not None:
                raise RuntimeError(self.setup_error)
            if self.protocol is not None:
                wire.protocol.PROTOCOL = self.protocol.encode("ascii")  # this process only
        return spec.node, self.inner.setup(spec)

    def step(self, state, left, right):
        node, inner = state
        if self._mine(node):
            if self.slow_s:
                time.sleep(self.slow_s)
            frames = np.concatenate([left[0].frame, right[0].frame, left[1].frame,
                                     right[1].frame])
            if self.at_frame is not None and np.any(frames == self.at_frame):
                if self.action in ("nan", "misframe"):
                    (cent, hyp), stats = self.inner.step(inner, left, right)
                    bad = Hypotheses(hyp.frame + (10**6 if self.action == "misframe" else 0),
                                     np.full_like(hyp.X, np.nan) if self.action == "nan"
                                     else hyp.X, hyp.rms_px, hyp.ray_ptr, hyp.ray_gid,
                                     hyp.ray_cam, hyp.ray_uv)
                    return (cent, bad), stats
                self._fire()
        return self.inner.step(inner, left, right)

    def _fire(self):
        if self.action == "raise":
            raise RuntimeError(f"injected fault at frame {self.at_frame}")
        if self.action == "sigkill":
            os.kill(os.getpid(), signal.SIGKILL)
        elif self.action == "sigstop":
            os.kill(os.getpid(), signal.SIGSTOP)
        elif self.action == "exit":
            os._exit(self.exit_code)
        elif self.action == "sleep":
            time.sleep(self.sleep_s)



PROGRAMS = {"fault": FaultProgram}
