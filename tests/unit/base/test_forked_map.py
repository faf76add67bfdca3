"""Groups of work in forked processes: the results of running them here, a child's error raised here."""

import os
import warnings

import numpy as np
import pytest

from drakehand.base import forked_map as fm


def test_groups_after_the_first_run_in_child_processes_and_return_in_order():
    unpicklable = lambda x: x  # noqa: E731 - a closure the children inherit, never pickled
    out = fm.forked_map(lambda group: (os.getpid(), [unpicklable(g) ** 2 for g in group]), [[1, 2], [3], [4, 5]])
    assert [squares for _, squares in out] == [[1, 4], [9], [16, 25]]
    pids = [pid for pid, _ in out]
    assert pids[0] == os.getpid() and len(set(pids)) == 3


def test_a_childs_exception_is_raised_here():
    def fail_on_three(group):
        if 3 in group:
            raise ValueError(f"bad group {group}")
        return group

    with pytest.raises(ValueError, match=r"bad group \[3\]"):
        fm.forked_map(fail_on_three, [[1], [3]])


def test_a_child_that_dies_is_named():
    with pytest.raises(RuntimeError, match="worker process stopped"):
        fm.forked_map(lambda group: os._exit(3) if group == [2] else group, [[1], [2]])


def test_where_fork_is_not_allowed_the_groups_run_here_with_a_warning(monkeypatch):
    monkeypatch.setattr(fm, "_why_not_fork", lambda: "this is a daemonic process")
    with pytest.warns(UserWarning, match="daemonic process; the 2 groups run in this process"):
        out = fm.forked_map(lambda group: (os.getpid(), group), [[1], [2]])
    assert out == [(os.getpid(), [1]), (os.getpid(), [2])]
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # one group: nothing to share, no warning
        assert fm.forked_map(sum, [[1, 2]]) == [3]


def test_split_evenly_keeps_order_and_balances_sizes():
    assert fm.split_evenly("abcde", 2) == [list("abc"), list("de")]
    assert fm.split_evenly("abcde", 2, [1, 1, 1, 1, 10]) == [list("abcd"), ["e"]]
    assert fm.split_evenly("abc", 2, [10, 1, 1]) == [["a"], ["b", "c"]]
    assert fm.split_evenly("ab", 5) == [["a"], ["b"]]
    groups = fm.split_evenly(range(20), 3, np.arange(20) + 1)
    assert sum(groups, []) == list(range(20)) and all(groups)
    totals = [sum(g) + len(g) for g in groups]
    assert max(totals) - min(totals) <= 20  # within one item's size
