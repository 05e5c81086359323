"""The coordinator's frame ledger and `unstack_frames`, without processes."""

import numpy as np
import pytest

from distmocap.reconstruct.frame import Centroids, Hypotheses, stack_frames, unstack_frames
from distmocap.runtime.ledger import Batch, FrameDone, FrameLedger


def cent_of(frame, n, cams=(0, 1)):
    """`n` centroids of `frame` spread over `cams`, gids 0..n-1."""
    cam = np.resize(np.asarray(cams, np.int32), n)
    uv = np.column_stack([np.arange(n) + frame * 100.0, np.arange(n) * 2.0])
    return Centroids(np.full(n, frame), cam, uv, np.arange(n))


def hyp_of(frame, gids):
    """One hypothesis of `frame` with one ray per gid."""
    gids = np.asarray(gids, np.int64)
    return Hypotheses(np.array([frame]), np.full((1, 3), float(frame)), np.array([0.5]),
                      np.array([0, len(gids)]), gids, np.zeros(len(gids), np.int32),
                      np.zeros((len(gids), 2)))


def ledger(window=4, batch=1, policy="every_frame"):
    return FrameLedger(window, batch, policy, n_cameras=2)


def feed(led, frame, n=3, t=0):
    frame, cent = led.check((frame, cent_of(frame, n)))
    return led.take(frame, cent, now_ns=t, now_s=t * 1e-9)


def test_frames_in_batches_under_the_credit_window():
    led = ledger(window=4, batch=2)
    assert feed(led, 0) is None  # waits for its batch
    b = feed(led, 1)
    assert isinstance(b, Batch) and b.frames == (0, 1) and b.key == 0
    assert sorted(led.inflight) == [0, 1] and led.room == 2
    assert feed(led, 2) is None
    b2 = feed(led, 3)
    assert b2.frames == (2, 3)
    assert led.room == 0 and led.blocked and led.max_in_flight == 4
    # gids of a batch are unique: frame 1's shifted past frame 0's
    assert b.cent.gid.tolist() == [0, 1, 2, 3, 4, 5]


def test_flush_sends_a_short_batch_at_the_end_or_when_the_window_is_full():
    led = ledger(window=3, batch=2)
    feed(led, 0)
    assert led.flush(exhausted=False, now_s=0.0) is None  # room for the rest of its batch
    assert led.flush(exhausted=True, now_s=0.0).frames == (0,)  # the source is exhausted
    assert feed(led, 1) is None
    assert feed(led, 2).frames == (1, 2)
    led.resolve((0,), cent_of(0, 0), hyp_of(0, []), 1)
    assert feed(led, 3) is None
    # 1, 2 in flight and 3 pending fill the window: only results free credit, so 3 goes alone
    assert led.flush(exhausted=False, now_s=0.0).frames == (3,)


def test_results_unbatched_in_frame_order_with_gids_shifted_back():
    led = ledger(window=4, batch=2)
    feed(led, 0, n=3)
    b = feed(led, 1, n=2)
    cent = b.cent.take(np.array([4, 0, 3]))  # what the root left, out of order
    hyp = _concat([hyp_of(1, [3, 4]), hyp_of(0, [1, 2])])
    done = led.resolve(b.frames, cent, hyp, t_out_ns=5_000)
    assert done == [FrameDone(0, True, 0, 5_000), FrameDone(1, True, 0, 5_000)]
    out = list(led.ready())
    assert [o.frame for o in out] == [0, 1] and all(o.ok for o in out)
    assert out[0].centroids.gid.tolist() == [0] and out[1].centroids.gid.tolist() == [1, 0]
    assert out[0].hypotheses.ray_gid.tolist() == [1, 2]
    assert out[1].hypotheses.ray_gid.tolist() == [0, 1]  # 3, 4 shifted back by 3
    assert led.idle


def _concat(parts):
    from distmocap.reconstruct.frame import concat_hypotheses
    return concat_hypotheses(parts)


def test_unstack_frames_inverts_stack_frames():
    tables = [cent_of(5, 4), cent_of(6, 0), cent_of(7, 3)]
    cent, offsets = stack_frames(tables)
    assert offsets == [0, 4, 4]
    hyp = _concat([hyp_of(7, [4, 6]), hyp_of(5, [0, 3])])
    parts = unstack_frames(cent, hyp, (5, 6, 7), offsets)
    for (c, h), want in zip(parts, tables):
        assert c.gid.tolist() == want.gid.tolist() and c.frame.tolist() == want.frame.tolist()
        np.testing.assert_array_equal(c.uv, want.uv)
    assert [len(h) for _, h in parts] == [1, 0, 1]
    assert parts[2][1].ray_gid.tolist() == [0, 2]
    one = unstack_frames(tables[0], hyp_of(5, [1]), (5,), [0])
    assert one[0][0] is tables[0]  # a batch of one frame is not copied


def test_outcomes_wait_for_their_turn():
    led = ledger(window=4)
    for f in range(3):
        feed(led, f)
    led.resolve((1,), cent_of(1, 0), hyp_of(1, []), t_out_ns=1)
    assert not led.head_ready and list(led.ready()) == []
    led.resolve((0,), cent_of(0, 0), hyp_of(0, []), t_out_ns=1)
    assert [o.frame for o in led.ready()] == [0, 1]
    assert list(led.inflight) == [2]


def test_latency_policy_drops_a_frame_that_finds_the_window_full():
    led = ledger(window=2, policy="latency")
    feed(led, 0)
    feed(led, 1)
    assert not led.blocked  # the source never waits
    done = feed(led, 2, t=7)
    assert isinstance(done, FrameDone) and not done.ok and "credit window" in done.reason
    assert done.t_in_ns == done.t_out_ns == 7
    led.resolve((0,), cent_of(0, 0), hyp_of(0, []), 9)
    led.resolve((1,), cent_of(1, 0), hyp_of(1, []), 9)
    out = list(led.ready())
    assert [(o.frame, o.ok) for o in out] == [(0, True), (1, True), (2, False)]


def test_lost_overtaken_and_late_frames():
    led = ledger(window=8)
    for f in range(4):
        feed(led, f, t=f)
    done = led.lose([1, 99], "node 3 died", now_ns=10)  # 99 was never in flight
    assert done == [FrameDone(1, False, 1, 10, "node 3 died")]
    # the result of frame 3 overtakes 0 and 2: lost inside the tree
    over = led.overtaken(3, now_ns=11)
    assert [d.frame for d in over] == [0, 2] and "overtaken by frame 3" in over[0].reason
    led.resolve((3,), cent_of(3, 0), hyp_of(3, []), 12)
    led.resolve((0,), cent_of(0, 0), hyp_of(0, []), 13)  # too late: already lost
    assert led.late_results == 1
    out = list(led.ready())
    assert [(o.frame, o.status) for o in out] == [(0, "lost"), (1, "lost"), (2, "lost"),
                                                   (3, "ok")]
    assert out[1].reason == "node 3 died"


def test_stall_clock_starts_with_the_first_frame_and_restarts_on_results():
    led = ledger(window=4)
    assert led.stalled(100.0, 5.0) == ([], 100.0)  # nothing in flight: no stall
    led.check((0, cent_of(0, 1)))
    led.take(0, cent_of(0, 1), 0, now_s=10.0)
    assert led.stalled(14.0, 5.0)[0] == []
    led.heard(14.0)
    assert led.stalled(19.0, 5.0)[0] == []
    frames, silent = led.stalled(19.5, 5.0)
    assert frames == [0] and silent == pytest.approx(5.5)
    assert led.stalled(20.0, 5.0)[0] == []  # the clock restarted


def test_fail_and_abandon_account_for_every_frame():
    led = ledger(window=8, batch=3)
    for f in range(4):
        feed(led, f)  # 0, 1, 2 in flight, 3 pending
    done = led.fail("the run ended", now_ns=5)
    assert sorted(d.frame for d in done) == [0, 1, 2, 3] and not any(d.ok for d in done)
    assert [o.frame for o in led.ready(every=True)] == [0, 1, 2, 3]
    led2 = ledger(window=8, batch=3)
    for f in range(4):
        feed(led2, f)
    done, forgotten = led2.abandon(now_ns=6)
    assert sorted(d.frame for d in done) == [0, 1, 2, 3] and forgotten == [0, 1, 2]
    assert led2.idle and led2.last_frame == 3  # frame numbers keep increasing across streams


def test_source_items_are_checked():
    led = ledger()
    with pytest.raises(ValueError, match="several frames"):
        led.check(Centroids(np.array([0, 1]), np.zeros(2), np.zeros((2, 2)), np.arange(2)))
    with pytest.raises(TypeError, match="a Centroids or a"):
        led.check("frame")
    with pytest.raises(ValueError, match="other frame numbers"):
        led.check((3, cent_of(4, 1)))
    with pytest.raises(ValueError, match="camera index out of range"):
        led.check((0, cent_of(0, 3, cams=(0, 2))))
    assert led.check(cent_of(0, 2))[0] == 0
    assert led.check(Centroids.empty())[0] == 1  # an empty table takes the next number
    with pytest.raises(ValueError, match="increasing order"):
        led.check((1, cent_of(1, 1)))
    with pytest.raises(ValueError, match="batch_frames"):
        FrameLedger(2, 3, "every_frame", 2)
