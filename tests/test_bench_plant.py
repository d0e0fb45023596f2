"""bench plant through the CLI's entry points: JSON shape and consistent figures (not speed)."""

from __future__ import annotations

import argparse
import json

import pytest

from bench import bench_plant


def _run(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str]:
    parser = argparse.ArgumentParser()
    bench_plant.add_arguments(parser)
    code = bench_plant.run(parser.parse_args(list(argv)))
    return code, capsys.readouterr().out.strip().splitlines()[-1]


def test_small_run_prints_consistent_json(capsys) -> None:
    code, last = _run(capsys, "--vehicles", "3,7", "--frames", "2", "--repeats", "1")
    assert code == 0
    out = json.loads(last)
    assert out["vehicles"] == [3, 7]
    for key in ("numpy_ms_per_frame", "numba_ms_per_frame", "speedup"):
        assert len(out[key]) == 2 and all(v > 0 for v in out[key])
    for ref, fast, ratio in zip(out["numpy_ms_per_frame"], out["numba_ms_per_frame"], out["speedup"], strict=True):
        assert ratio == pytest.approx(ref / fast, rel=0.05, abs=0.06)
    assert out["compile_s"] >= 0


def test_bad_sizes_are_refused(capsys) -> None:
    assert _run(capsys, "--vehicles", "4,x")[0] == 2
    assert _run(capsys, "--vehicles", "0")[0] == 2
