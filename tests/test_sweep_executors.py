"""Executors of sweeps: the local pool and a real dask cluster on 127.0.0.1 give the same results."""

import math

import pytest

from ehvs_analysis.sweep.executors import ExecutorError, open_executor


def test_local_pool_maps_in_order_and_as_completed():
    items = list(range(40))
    with open_executor(workers=2) as ex:
        assert ex.workers == 2 and "local" in ex.description
        assert list(ex.map(math.factorial, items)) == [math.factorial(i) for i in items]
        assert sorted(ex.map(math.factorial, items, ordered=False)) == sorted(
            math.factorial(i) for i in items)


def test_an_error_in_a_worker_reaches_the_caller():
    with open_executor(workers=1) as ex, pytest.raises(ValueError, match="math domain"):
        list(ex.map(math.sqrt, [4.0, -1.0]))


@pytest.mark.parametrize(("kw", "match"), [
    ({"workers": 0}, "--workers 0; allowed: an integer >= 1"),
    ({"workers": 1.5}, "allowed: an integer"),
    ({"scheduler": "127.0.0.1:8786"}, "allowed: tcp://HOST:PORT"),
])
def test_bad_arguments_are_one_line_before_anything_starts(kw, match):
    with pytest.raises(ExecutorError, match=match):
        open_executor(**kw)


def test_unreachable_scheduler_is_one_line(monkeypatch):
    from ehvs_analysis.sweep import executors

    monkeypatch.setattr(executors, "CONNECT_TIMEOUT_S", 1.0)
    with pytest.raises(ExecutorError, match="no dask scheduler answered"), \
            open_executor(scheduler="tcp://127.0.0.1:9"):
        pass


@pytest.mark.slow
def test_dask_cluster_gives_the_local_results(dask_cluster):
    items = list(range(30))
    with open_executor(scheduler=dask_cluster) as ex:
        assert ex.workers == 2 and "dask" in ex.description
        assert list(ex.map(math.factorial, items)) == [math.factorial(i) for i in items]
