"""The spawner protocol and its typed notices (the fork server's JSON lines), without
processes."""

import json

import pytest

from distmocap.runtime.forkserver import ForkServer
from distmocap.runtime.forkserver.notices import (
    ServerHello,
    SetupAnswer,
    SetupFiles,
    Warming,
    bye_record,
    line_of,
    message_of_line,
)
from distmocap.runtime.spawner import Bye, Exited, Spawned, Spawner
from distmocap.runtime.wire.messages import SchemaError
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


def test_fork_server_notices_are_typed_json_lines():
    notes = [Spawned(3, 99, 1), Exited(3, 99, -9), Exited(4, 0, 1, "bad spec"),
             Bye(12, cpu_user_s=1.5), ServerHello(12, 0.5, 0.1, "DMC/1"), SetupAnswer(True),
             Warming(12, None), SetupFiles({"name": "concat"}, "rig.npz", None, None)]
    for note in notes:
        line = line_of(note)
        assert line.endswith(b"\n") and line.count(b"\n") == 1
        assert message_of_line(line) == note
    assert json.loads(line_of(Exited(3, 99, -9))) == {"v": 1, "kind": "exited", "node": 3,
                                                        "pid": 99, "returncode": -9}
    assert bye_record(Bye(12, cpu_user_s=1.5)) == {"bye": 12, "cpu_user_s": 1.5}


@pytest.mark.parametrize("line, match", [
    (b'{"v": 1, "kind": "exited", "node": 3, "pid": 99}', "lacks returncode"),
    (b'{"v": 1, "kind": "spawned", "node": "3", "pid": 99}', "node must be int"),
    (b'{"v": 1, "kind": "exit", "node": 3}', "unknown fork server message kind 'exit'"),
    (b'{"v": 2, "kind": "bye"}', "speaks fork server protocol v2, expected v1"),
    (b'{"spawned": 3, "pid": 99}', "speaks fork server protocol vNone"),
    (b'{"v": 1, "kind": "bye", "pid": 5, "extra": 1}', "unknown field 'extra'"),
    (b'[1, 2]', "header must be a map"),
    (b'{"v": 1,', "not a JSON line"),
])
def test_a_malformed_fork_server_line_is_one_line_error(line, match):
    with pytest.raises(SchemaError, match=match) as info:
        message_of_line(line)
    assert "\n" not in str(info.value)


def test_a_notice_that_breaks_the_schema_is_not_written():
    with pytest.raises(ValueError, match="pid must be an integer in"):
        line_of(Spawned(3, 0))
