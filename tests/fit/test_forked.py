"""The forked child of ahs.fit.forked: results, failures, and when it declines to fork."""

from __future__ import annotations

import os

import numpy as np
import pytest

from ahs.fit import forked

needs_fork = pytest.mark.skipif(forked.usable_cores() < 2 or not hasattr(os, "fork"),
                                reason="needs fork and two usable cores")


def _pid_and_sum(a: np.ndarray) -> tuple[int, float]:
    return os.getpid(), float(a.sum())


@needs_fork
def test_the_child_returns_the_function_s_value_from_another_process():
    a = np.arange(10.0)
    child = forked.start(_pid_and_sum, a)
    assert child is not None
    pid, total = child.result()
    assert pid != os.getpid() and total == 45.0


def _boom() -> None:
    raise ValueError("the child's own message")


@needs_fork
def test_an_exception_in_the_child_comes_back_as_child_failed_with_its_traceback():
    child = forked.start(_boom)
    with pytest.raises(forked.ChildFailed, match="the child's own message"):
        child.result()


def _die() -> None:
    os._exit(3)


@needs_fork
def test_a_child_that_dies_without_a_result_is_reported():
    child = forked.start(_die)
    with pytest.raises(forked.ChildFailed, match="exit code 3"):
        child.result()


def _sleep() -> None:
    import time

    time.sleep(60)


@needs_fork
def test_cancel_stops_a_running_child():
    child = forked.start(_sleep)
    child.cancel()
    assert not child._proc.is_alive()
    child.cancel()  # idempotent


def test_one_usable_core_does_not_fork(monkeypatch):
    monkeypatch.setattr(forked, "usable_cores", lambda: 1)
    assert forked.start(_pid_and_sum, np.zeros(1)) is None


def test_no_child_while_the_cores_are_shared():
    with forked.shared_cores():
        assert not forked.allowed() and forked.start(_pid_and_sum, np.zeros(1)) is None
        with forked.shared_cores(False):  # a scope that does not share leaves it so
            assert not forked.allowed()
    assert forked.allowed()


@needs_fork
def test_side_by_side_runs_both_and_falls_back_when_the_child_fails(monkeypatch):
    here_pid = os.getpid()
    a, b, ok = forked.side_by_side(lambda: os.getpid(), _pid_and_sum, np.arange(4.0))
    assert ok and a == here_pid and b[0] != here_pid and b[1] == 6.0
    a, b, ok = forked.side_by_side(lambda: "here", _boom)
    assert (a, b, ok) == ("here", None, False)
    with forked.shared_cores():  # declined: here runs, there is left to the caller
        assert forked.side_by_side(lambda: 1, _pid_and_sum, np.zeros(1)) == (1, None, False)


@needs_fork
def test_split_map_is_the_plain_map():
    items = [np.arange(k, dtype=float) for k in range(7)]
    assert forked.split_map(lambda a: float(a.sum()), items) == [float(a.sum()) for a in items]
    assert forked.split_map(lambda a: a, []) == []


def _allowed_in_child(_: object) -> bool:
    return forked.allowed()


@needs_fork
def test_neither_side_of_a_side_by_side_run_forks_again():
    """Each side has one core: a side_by_side (or split_map) inside either runs in one
    process, and the cores are free again afterwards."""
    a, b, ok = forked.side_by_side(forked.allowed, _allowed_in_child, None)
    assert ok and a is False and b is False
    inner, _, inner_ok = forked.side_by_side(lambda: forked.side_by_side(lambda: 1, _pid_and_sum, np.zeros(1)),
                                             _pid_and_sum, np.zeros(1))
    assert inner == (1, None, False)
    assert forked.allowed()
