"""The spawner protocol and its typed notices, without processes."""

from distmocap.runtime.forkserver import ForkServer
from distmocap.runtime.spawner import Bye, Exited, Spawned, Spawner, notice_of
from distmocap.runtime.topology import RuntimeConfig, WorkerConfig
from distmocap.runtime.worker import RemoteHost

MEMBERS = ("name", "pid", "hello", "bye", "clock_offset_ns", "pollable", "spawn", "kill_node",
           "beat", "notices", "alive", "death_text", "node_verdict", "close")


def test_both_hosts_implement_the_spawner_protocol():
    host = RemoteHost(None, "w1", WorkerConfig(address="tcp://127.0.0.1:5999"), RuntimeConfig())
    assert isinstance(host, Spawner)
    for cls in (ForkServer, RemoteHost):
        missing = [m for m in MEMBERS if not hasattr(cls, m) and m not in cls.__init__.__code__
                   .co_names]
        assert not missing, (cls.__name__, missing)


def test_notices_are_typed():
    assert notice_of({"spawned": 3, "pid": 99, "attempt": 1}) == Spawned(3, 99, 1)
    assert notice_of({"exit": 3, "pid": 99, "returncode": -9}) == Exited(3, 99, -9)
    assert notice_of({"exit": 4, "pid": 0, "returncode": 1, "error": "bad spec"}) == \
        Exited(4, 0, 1, "bad spec")
    assert notice_of({"bye": 12, "cpu_user_s": 1.5}) == Bye({"bye": 12, "cpu_user_s": 1.5})
    assert notice_of({"warming": True}) is None
