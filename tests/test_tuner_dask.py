"""Dask executor: a tune through dask://HOST:PORT on a local in-process cluster (loopback only)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest

from services.tuner.evaluator import SyntheticEvaluator
from services.tuner.runner import ExecutorSpecError, make_executor
from services.tuner.space import builtin_space
from services.tuner.tune import TuneConfig, tune

distributed = pytest.importorskip("distributed")


@pytest.mark.timeout(60)
def test_dask_executor_gives_the_same_result_as_inline(tmp_path: Path) -> None:
    space = builtin_space()
    ev = SyntheticEvaluator(space)
    cfg = TuneConfig(
        out_dir=tmp_path / "inline", n_init=10, refine_rounds=1, n_refine=4, train_layouts=(0, 1),
        holdout_layouts=(1000,), progress=False, plots=False,
    )  # fmt: skip
    with make_executor("inline") as h:
        ref = tune(space, ev, cfg, h)
    with distributed.LocalCluster(
        n_workers=1, threads_per_worker=2, processes=False, dashboard_address=None,
        host="127.0.0.1", protocol="tcp",
    ) as cluster:  # fmt: skip
        address = cluster.scheduler_address
        assert address.startswith("tcp://127.0.0.1:")
        with make_executor("dask://" + address.removeprefix("tcp://")) as h:
            assert h.max_in_flight == 4  # 2 x the cluster's threads
            res = tune(space, ev, dataclasses.replace(cfg, out_dir=tmp_path / "dask"), h)
        (worker,) = cluster.workers.values()
        executed = worker.state.executed_count  # the evaluations really ran on the cluster's worker
    assert res.tuned == ref.tuned
    assert res.report["comparison"] == ref.report["comparison"]
    assert res.report["budget"]["evaluations_run"] == ref.report["budget"]["evaluations_run"] > 0
    assert executed == res.report["budget"]["evaluations_run"]


def test_bad_dask_address_is_a_clear_error() -> None:
    with pytest.raises(ExecutorSpecError, match="expected dask://HOST:PORT"):
        with make_executor("dask://nohostport"):
            pass
    with pytest.raises(ExecutorSpecError, match="expected process, thread, inline or dask://HOST:PORT"):
        with make_executor("ray://x:1"):
            pass
