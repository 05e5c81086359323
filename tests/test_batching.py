"""Adaptive batching (`distmocap.runtime.batching`) without processes: the real `FrameLedger`
and `AdaptiveBatching` fed by a simulated source and tree with made-up timings."""

import math
from collections import deque

import numpy as np
import pytest

from distmocap.reconstruct.frame import Centroids, Hypotheses
from distmocap.runtime.batching import AdaptiveBatching, Choice, FixedBatching, fit_line
from distmocap.runtime.ledger import FrameLedger

# a tree of made-up costs: traversal L(B) and bottleneck service S(B) per batch, seconds
FAST = (lambda B: 0.030 + 0.004 * B, lambda B: 0.012 + 0.003 * B)


def simulate(batching, tree, gap, n_frames, cap=64, slow=None, seed=0):
    """Stream `n_frames` through a simulated pipelined tree.

    The source holds frame i from i * gap on (a live source; gap ~ 0: a file). The tree is a
    FIFO pipeline: a batch of B frames sent at t leaves at max(t + L(B), previous exit + S(B)),
    with 5 % noise; `slow(t)` multiplies both (a tree that gets slower or faster). The ledger and
    the batching are the coordinator's own classes, wired as the coordinator wires them.

    Returns
    -------
    dict: take (T,) and out (T,) times of every frame, sizes (batches sent), choices (one per
    result: (B, k)), the last Choice
    """
    rng = np.random.default_rng(seed)
    L, S = tree
    led = FrameLedger(cap, 1, "every_frame", n_cameras=1)

    def apply(choice):
        if batching.adaptive:
            led.set_batching(choice.batch_frames, choice.window, choice.max_wait_s, fill=True)
        else:
            led.set_batching(choice.batch_frames, batching.window)

    apply(batching.decide())
    flight = deque()
    last_exit = -math.inf
    take, out, sizes, choices = {}, {}, [], []
    t, i, ready_since, steps = 0.0, 0, 0.0, 0
    empty_c, empty_h = Centroids.empty(), Hypotheses.empty()

    def send(batch, now):
        nonlocal last_exit
        B = len(batch.frames)
        f = slow(now) if slow is not None else 1.0
        noise = rng.lognormal(0.0, 0.05, 2)
        exit_t = max(now + f * L(B) * noise[0], last_exit + f * S(B) * noise[1])
        last_exit = exit_t
        batching.sent(batch.key, B, now, batch.first_s)
        sizes.append(B)
        flight.append((exit_t, batch))

    while len(out) < n_frames:
        t_src = max(i * gap, t) if i < n_frames and not led.blocked else math.inf
        t_exit = flight[0][0] if flight else math.inf
        first = led.pending_first_s
        t_flush = max(t, first + led.max_wait_s + 1e-9) if first is not None and led.room > 0 \
            else math.inf
        t = min(t_src, t_exit, t_flush)
        steps += 1
        assert steps < 20 * n_frames and t < math.inf, "the simulated run does not advance"

        if t == t_exit:
            _, batch = flight.popleft()
            was_blocked = led.blocked
            for d in led.resolve(batch.frames, empty_c, empty_h, int(t * 1e9)):
                out[d.frame] = t
            list(led.ready())
            batching.result(batch.key, t)
            choice = batching.decide()
            choices.append((choice.batch_frames, choice.batches_in_flight))
            apply(choice)
            if was_blocked and not led.blocked:
                ready_since = t
            if i < n_frames and not led.blocked and i * gap <= t:
                continue  # as the coordinator: the source first, then a short batch maybe
        elif t == t_src:
            frame, cent = led.check((i, empty_c))
            batching.arrival(t, max(ready_since, i * 0.0))
            ready_since = t
            take[frame] = t
            i += 1
            b = led.take(frame, cent, int(t * 1e9), t)
            if b is not None:
                send(b, t)
        b = led.flush(i == n_frames, t)
        if b is not None:
            send(b, t)
    frames = sorted(out)
    return {"take": np.array([take[f] for f in frames]), "out": np.array([out[f] for f in frames]),
            "sizes": sizes, "choices": choices, "choice": batching.decide()}


def steady(run, share=0.5):
    """Throughput (frames/s) and p95 latency (s) over the last `share` of the frames."""
    n = len(run["out"])
    tail = slice(int(n * (1 - share)), n)
    out, take = run["out"][tail], run["take"][tail]
    lat = out - take
    return (len(out) - 1) / (out[-1] - out[0]), float(np.percentile(lat, 95))


def best_feasible_fps(tree, gap, budget, cap=64, kmax=4):
    """What the true model allows: the most frames/s of any (B, k) whose latency (fill + time in
    a queued tree) is within the budget."""
    L, S = tree
    best = 0.0
    for B in range(1, cap + 1):
        for k in range(1, kmax + 1):
            if B * k > cap:
                continue
            fps = min(B / S(B), k * B / L(B), 1 / gap if gap else math.inf)
            if (B - 1) * gap + max(L(B), k * S(B)) <= budget:
                best = max(best, fps)
    return best


def test_fast_source_converges_to_big_batches_within_the_budget():
    budget = 0.2
    run = simulate(AdaptiveBatching(budget, 64), FAST, gap=0.0005, n_frames=3000)
    fps, p95 = steady(run)
    assert p95 <= budget
    best = best_feasible_fps(FAST, 0.0005, budget)
    assert fps >= 0.65 * best, (fps, best)
    # converged: the last 20 choices are one choice, a batch of several frames
    last = run["choices"][-20:]
    assert len(set(last)) == 1 and last[0][0] >= 8, last
    # against a fixed batch of 1, one batch in flight (the same tree, the same source)
    one = simulate(FixedBatching(1, 1), FAST, gap=0.0005, n_frames=400)
    assert fps >= 5 * steady(one)[0]


def test_a_source_slower_than_the_tree_gets_small_batches():
    """50 frames/s, the tree keeps up with one frame per message: filling a batch would only
    cost latency."""
    budget = 0.2
    run = simulate(AdaptiveBatching(budget, 64), FAST, gap=0.02, n_frames=600)
    fps, p95 = steady(run)
    assert fps == pytest.approx(50.0, rel=0.03)  # every frame the source makes
    assert set(run["sizes"][-50:]) <= {1, 2}
    assert p95 <= 0.5 * budget
    # the same source with a fixed batch of 8 waits for its frames
    eight = simulate(FixedBatching(8, 16), FAST, gap=0.02, n_frames=300)
    assert steady(eight)[1] > 2 * p95


def test_reacts_to_a_tree_that_gets_slower_then_faster():
    budget = 0.3

    def slow(t):
        return 3.0 if 8.0 <= t < 16.0 else 1.0

    batching = AdaptiveBatching(budget, 64)
    run = simulate(batching, FAST, gap=0.0005, n_frames=7000, slow=slow)
    out, take = run["out"], run["take"]
    lat = out - take
    phases = {"fast": (4.0, 8.0), "slow": (12.0, 16.0), "fast again": (20.0, out[-1])}
    assert out[-1] > 24.0  # the run reached the last phase
    seen = {}
    for name, (a, b) in phases.items():
        sel = (out >= a) & (out < b)
        assert sel.sum() > 50, name
        seen[name] = (sel.sum() / (b - a), float(np.percentile(lat[sel], 95)))
        assert seen[name][1] <= budget, (name, seen[name])
    # three times slower: it re-chose its batches (a fixed choice would miss the budget)
    L, S = FAST
    slow_tree = (lambda B: 3 * L(B), lambda B: 3 * S(B))
    assert seen["slow"][0] >= 0.5 * best_feasible_fps(slow_tree, 0.0005, budget)
    assert seen["fast again"][0] >= 0.7 * seen["fast"][0]
    sizes = dict(zip(("fast", "slow"), (run["sizes"][len(run["sizes"]) // 10],
                                         run["sizes"][int(len(run["sizes"]) * 0.45)])))
    assert sizes["slow"] < sizes["fast"], sizes


def test_a_budget_out_of_reach_gives_the_least_latency():
    tree = (lambda B: 0.3 + 0.01 * B, lambda B: 0.3 + 0.01 * B)
    batching = AdaptiveBatching(0.1, 32)
    run = simulate(batching, tree, gap=0.0005, n_frames=60)
    choice = run["choice"]
    assert (choice.batch_frames, choice.batches_in_flight) == (1, 1)
    assert not choice.meets_budget and choice.latency_s > 0.1


def test_steady_state_never_exceeds_an_achievable_budget_across_trees():
    for seed, (a, b, gap, budget) in enumerate([(0.05, 0.002, 0.001, 0.25), (0.01, 0.01, 0.0,
                                                                             0.15),
                                                (0.08, 0.0005, 0.004, 0.4)]):
        tree = (lambda B, a=a, b=b: a + b * B, lambda B, a=a, b=b: 0.4 * a + b * B)
        run = simulate(AdaptiveBatching(budget, 32), tree, gap=gap, n_frames=1500, cap=32,
                       seed=seed)
        fps, p95 = steady(run)
        assert p95 <= budget, (a, b, gap, budget, p95)
        assert fps >= 0.6 * best_feasible_fps(tree, gap, budget, cap=32)


def test_lost_batches_give_no_sample_and_a_result_forgets_the_batches_before_it():
    bt = AdaptiveBatching(0.1, 8)
    bt.sent(0, 2, 0.0, 0.0)
    bt.sent(2, 2, 0.01, 0.01)
    bt.sent(4, 2, 0.02, 0.02)
    bt.lost(0)
    bt.result(4, 0.05)  # 2 was overtaken: lost inside the tree
    assert bt._flight == {} and [(k, b, m.n) for k, t in bt.in_tree.items()
                                 for b, m in t.items()] == [(2, 2, 1)]
    bt.result(2, 0.06)  # late: ignored
    assert sum(m.n for t in bt.in_tree.values() for m in t.values()) == 1


def test_choices_respect_the_credit_window_and_start_small():
    bt = AdaptiveBatching(0.5, 6, max_batches=4)
    assert bt.decide() == Choice(1, 2)
    for j in range(200):
        bt.arrival(j * 0.001, j * 0.001)
        bt.sent(j, bt.choice.batch_frames, j * 0.01, j * 0.01)
        bt.result(j, j * 0.01 + 0.02)
        c = bt.decide()
        assert c.window <= 6 and c.batch_frames >= 1


def test_fit_line():
    assert fit_line([4], [0.2], [3]) == pytest.approx((0.2, 0.0))
    a, b = fit_line([1, 2, 4], [0.03, 0.04, 0.06], [1, 1, 1])
    assert a == pytest.approx(0.02) and b == pytest.approx(0.01)
    assert fit_line([1, 4], [0.05, 0.04], [1, 1])[1] == 0.0  # no negative slope
    a, b = fit_line([2, 4], [0.01, 0.05], [1, 1])  # no negative fixed cost
    assert a == 0.0 and b > 0


def test_ledger_sends_a_short_batch_after_max_wait():
    led = FrameLedger(16, 1, "every_frame", n_cameras=1)
    led.set_batching(4, 8, max_wait_s=0.05)
    for f, t in ((0, 1.0), (1, 1.02)):
        frame, cent = led.check((f, Centroids.empty()))
        assert led.take(frame, cent, int(t * 1e9), t) is None
    assert led.pending_first_s == 1.0
    assert led.flush(False, 1.04) is None
    b = led.flush(False, 1.05)
    assert b.frames == (0, 1) and b.first_s == 1.0 and led.pending_first_s is None
    led.set_batching(100, 100)  # clipped to the credit window
    assert (led.batch_frames, led.window) == (16, 16)
