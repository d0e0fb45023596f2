"""`bench avoidance --dask local` gives the process pool's JSON (but for the timings) on the same seed:
the rounds are deterministic and each scene is one task, batched as in the pool."""

from __future__ import annotations

import argparse
import json

import pytest

from bench import bench_avoidance

pytest.importorskip("distributed", reason="the 'distributed' package (pip install -e '.[dask]') is not installed")

TIMINGS = {"wall_s", "controller_s", "plant_s", "workers"}
CAMPAIGN = ("--scenes", "2", "--rounds", "2", "--seed", "5", "--time-limit", "20",
            "--methods", "cbf_qp,apf,none", "--workers", "2", "--json")


def _report(capsys: pytest.CaptureFixture[str], *extra: str) -> dict:
    parser = argparse.ArgumentParser()
    bench_avoidance.add_arguments(parser)
    assert bench_avoidance.run(parser.parse_args([*CAMPAIGN, *extra])) == 0
    return json.loads(capsys.readouterr().out.strip().splitlines()[-1])


def _without_timings(x):
    if isinstance(x, dict):
        return {k: _without_timings(v) for k, v in x.items() if k not in TIMINGS}
    return x


def test_dask_local_cluster_reproduces_the_process_pool_report(capsys, monkeypatch) -> None:
    monkeypatch.setattr(bench_avoidance, "TASK_ROUNDS", 2)  # one task per scene here: two tasks, two workers
    pool = _report(capsys)
    dask = _report(capsys, "--dask", "local")
    assert dask["workers"] == 2
    assert _without_timings(dask) == _without_timings(pool)
    # The comparison is not vacuous: rounds were flown to the end, and the methods flew them differently.
    methods = pool["methods"].values()
    assert pool["rounds"] == 4 and max(m["csr"] for m in methods) > 0
    assert len({m["min_separation_m"] for m in methods}) == 3


def test_an_unreachable_scheduler_is_a_clear_error(capsys) -> None:
    parser = argparse.ArgumentParser()
    bench_avoidance.add_arguments(parser)
    args = parser.parse_args(["--scenes", "1", "--rounds", "1", "--dask", "tcp://127.0.0.1:9", "--json"])
    assert bench_avoidance.run(args) == 2
    assert "no Dask scheduler at tcp://127.0.0.1:9" in capsys.readouterr().out
