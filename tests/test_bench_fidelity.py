"""`uavcluster bench fidelity`: the emulator half end to end (sped up), and the PX4 comparison rule.

The PX4 half needs a built PX4 SITL (PX4_SITL_BIN) and runs by hand; here it is unset, so the JSON
has px4, ratio and within_goal null. No assertion depends on the machine's speed: every figure is
vehicle time, and the bounds are physical ones.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys

from bench.bench_fidelity import FIGURES, compare
from tests.sitl import REPO


def test_emulator_half_prints_finite_physical_figures():
    env = {k: v for k, v in os.environ.items() if k != "PX4_SITL_BIN"}
    out = subprocess.run([sys.executable, "-m", "api.cli", "bench", "fidelity", "--json", "--speedup", "8"],
                         cwd=REPO, env=env, capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-3000:]
    result = json.loads(out.stdout.strip().splitlines()[-1])
    assert set(result) == {"emulator", "px4", "ratio", "within_goal"}
    assert result["px4"] is None and result["ratio"] is None and result["within_goal"] is None
    emu = result["emulator"]
    assert list(emu) == list(FIGURES)
    assert all(isinstance(v, float) and math.isfinite(v) for v in emu.values()), emu
    # A 10 m climb at PX4's 1.5 m/s takeoff speed cannot take less than 10/1.5 s.
    assert 10.0 / 1.5 < emu["takeoff_s"] < 60.0
    assert 0.0 < emu["rise_s"] <= emu["settle_s"] < 15.0
    assert 0.0 <= emu["overshoot_m"] < 5.0
    # 20 m in rise_s needs 16 m / rise_s on average; SIH's drag caps level flight at 9.8 m/s.
    assert 16.0 / emu["rise_s"] < emu["peak_speed_mps"] < 10.0
    assert 5.0 < emu["peak_tilt_deg"] <= 45.0 + 2.0  # MPC_TILTMAX_AIR plus the attitude loop's lag
    assert emu["rtl_s"] > 10.0
    assert 20.0 < emu["position_rate_hz"] < 40.0  # PX4's onboard link streams it at 30 Hz
    assert "hover jitter" in out.stderr and "climb" not in out.stdout


def test_within_goal_is_15_percent_on_four_figures_and_3_degrees_of_tilt():
    px4 = dict.fromkeys(FIGURES, 10.0)
    ratio, ok = compare(dict(px4), px4)
    assert ok and all(r == 1.0 for r in ratio.values())
    assert compare({**px4, "takeoff_s": 11.4}, px4)[1]
    assert not compare({**px4, "takeoff_s": 11.6}, px4)[1]
    assert not compare({**px4, "overshoot_m": 8.4}, px4)[1]
    assert compare({**px4, "peak_tilt_deg": 12.9}, px4)[1]
    assert not compare({**px4, "peak_tilt_deg": 13.1}, px4)[1]
    assert compare({**px4, "settle_s": 30.0, "rtl_s": 1.0}, px4)[1]  # reported, not part of the goal
    assert compare(px4, {**px4, "rtl_s": 0.0})[0]["rtl_s"] is None
