"""Housekeeping held for the end of a sample's chain (cip_ros.ros.housekeeping).

A fake clock drives it: jobs run at once without a loop, are held while samples flow,
run one per chain end (the node with the highest place only), oldest first, and never
later than LONGEST_HOLD_S.
"""

from __future__ import annotations

from cip_ros.ros.housekeeping import Housekeeping, LONGEST_HOLD_S, LOOP_GONE_S

MS = 1_000_000


class FakeClock:
    def __init__(self) -> None:
        self.now = 10_000 * MS

    def __call__(self) -> int:
        return self.now


def _house() -> tuple[Housekeeping, FakeClock, list[str]]:
    clock = FakeClock()
    house = Housekeeping(clock)
    return house, clock, []


def test_without_a_loop_a_job_runs_at_once() -> None:
    house, clock, ran = _house()
    house.run_or_hold('a', lambda: ran.append('a'))
    assert ran == ['a']
    house.register('plant', 5)
    house.run_or_hold('a', lambda: ran.append('b'))  # registered, but no chain has ended
    assert ran == ['a', 'b'] and house.held == 0


def test_while_samples_flow_jobs_wait_for_a_chain_end_one_at_a_time() -> None:
    house, clock, ran = _house()
    house.register('encoder', 1)
    house.register('plant', 5)
    house.chain_done(5)
    first, second = (lambda: ran.append('first')), (lambda: ran.append('second'))
    house.run_or_hold('encoder', first)
    house.run_or_hold('plant', second)
    house.run_or_hold('encoder', first)  # its timer again: not held twice
    assert ran == [] and house.held == 2
    clock.now += MS // 2
    house.chain_done(1)  # not the end of this process's chain
    assert ran == []
    house.chain_done(5)
    assert ran == ['first']
    clock.now += MS
    house.chain_done(5)
    assert ran == ['first', 'second'] and house.held == 0 and house.held_total == 2


def test_a_job_waits_no_longer_than_the_longest_hold() -> None:
    house, clock, ran = _house()
    house.register('plant', 5)
    house.chain_done(5)
    for name in 'abc':
        house.run_or_hold(name, lambda n=name: ran.append(n))  # type: ignore[misc]
    clock.now += int(LONGEST_HOLD_S * 1e9) + 1
    house.chain_done(5)  # one as usual, then every overdue one
    assert ran == ['a', 'b', 'c']


def test_a_stopped_loop_holds_nothing() -> None:
    house, clock, ran = _house()
    house.register('plant', 5)
    house.chain_done(5)
    clock.now += int(LOOP_GONE_S * 1e9) + 1
    house.run_or_hold('a', lambda: ran.append('a'))
    assert ran == ['a']


def test_an_overdue_job_runs_when_the_next_one_comes() -> None:
    house, clock, ran = _house()
    house.register('plant', 5)
    house.chain_done(5)
    house.run_or_hold('a', lambda: ran.append('a'))
    clock.now += int(LONGEST_HOLD_S * 1e9) + 1  # the loop stopped right after
    house.run_or_hold('b', lambda: ran.append('b'))
    assert ran == ['a', 'b']


def test_a_node_that_leaves_takes_its_jobs_and_its_place() -> None:
    house, clock, ran = _house()
    house.register('encoder', 1)
    house.register('plant', 5)
    assert house.chain_end == 5
    house.chain_done(5)
    house.run_or_hold('plant', lambda: ran.append('plant'))
    house.unregister('plant')
    assert house.held == 0 and house.chain_end == 1
    house.chain_done(1)
    house.run_or_hold('encoder', lambda: ran.append('encoder'))
    house.chain_done(1)
    assert ran == ['encoder']
    house.unregister('encoder')
    assert house.chain_end == 0


def test_the_longest_gap_between_chain_ends_covers_the_last_window() -> None:
    house, clock, _ = _house()
    house.register('plant', 5)
    assert house.longest_gap_ns() == 0
    for gap_ms in (1, 1, 7, 1):  # one pause of 7 ms among 1 ms samples
        house.chain_done(5)
        clock.now += gap_ms * MS
    house.chain_done(4)  # not the chain's end: not a sample of the process's loop
    house.chain_done(5)
    assert house.longest_gap_ns() == 7 * MS
    clock.now += 1000 * MS - 10 * MS  # the next window starts: the pause is still reported
    house.chain_done(5)
    for _ in range(3):
        clock.now += 1 * MS
        house.chain_done(5)
    assert house.longest_gap_ns() == 990 * MS  # the gap that ended the window was the longest
    clock.now += 1000 * MS
    house.chain_done(5)
    clock.now += 2 * MS
    house.chain_done(5)
    clock.now += 1000 * MS
    house.chain_done(5)  # two windows on, the old figures are gone
    clock.now += 1 * MS
    house.chain_done(5)
    assert house.longest_gap_ns() == 1000 * MS
