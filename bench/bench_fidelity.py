"""`uavcluster bench fidelity`: the emulator against real PX4 SIH, same flights, same measurements.

One vehicle flies three profiles over MAVLink (pymavlink, on the vehicle's offboard/API link: PX4
SITL's onboard link 14580+k -> 14540+k, the emulator's API link base+k), first on an emulator
process (free ports, estimator noise on, `--speedup` allowed), then, when PX4_SITL_BIN is set, on
PX4 SITL SIH instance 0 (etc dir: PX4_SITL_ETC, else the binary's ../etc; a fresh working dir,
so default parameters). Every time is vehicle time: the time_boot_ms of the newest message
received, so a sped-up emulator measures the same as one at wall speed.

Profiles and figures (z_ground = LOCAL_POSITION_NED.z when the takeoff is commanded):
  takeoff  MIS_TAKEOFF_ALT=10, arm, MAV_CMD_NAV_TAKEOFF (altitude NaN = MIS_TAKEOFF_ALT).
           takeoff_s: from the takeoff COMMAND_ACK to the first LOCAL_POSITION_NED sample with
           |(z_ground - z) - 10| <= 0.5 m.
  step     after 10 s of hover, SET_POSITION_TARGET_LOCAL_NED (position only) streamed at 20 Hz of
           vehicle time at the hover point (z = z_ground - 10), OFFBOARD after 1 s of stream, 3 s
           later the setpoint jumps 20 m north; 15 s recorded from that jump (t_step):
           rise_s      time from 10 % (2 m) to 90 % (18 m) of the step, linearly interpolated;
           settle_s    t_step to the first sample after the last one outside 20 +- 1 m (5 %);
           overshoot_m max northward progress - 20 m (0 if none);
           peak_speed_mps  max hypot(vx, vy) of LOCAL_POSITION_NED;
           peak_tilt_deg   max acos(cos(roll) cos(pitch)) of ATTITUDE;
           position_rate_hz LOCAL_POSITION_NED messages per vehicle second on this (offboard) link.
  rtl      from that point (20 m north at 10 m): DO_SET_MODE AUTO.RTL; rtl_s from its ACK to the
           first EXTENDED_SYS_STATE ON_GROUND or disarmed HEARTBEAT, whichever comes first.

The last line printed is one JSON object: {"emulator": {...}, "px4": {...} | null,
"ratio": {figure: emulator/px4} | null, "within_goal": bool | null}. within_goal: takeoff_s,
rise_s, overshoot_m and peak_speed_mps within 15 % of PX4's and peak_tilt_deg within 3 deg.
`--px4-runs N` flies PX4 N times and reports each figure's median (PX4's overshoot varies by
+-40 % from run to run). The hover jitter of LOCAL_POSITION_NED (std and sample-to-sample std
over the last 5 s of hover) and the climb profile go to stderr, to calibrate the emulator.

Wrap runs that start PX4 in `flock /tmp/px4.lock ...`: its ports are fixed.

    PX4_SITL_BIN=.../px4_sitl_default/bin/px4 uavcluster bench fidelity --json
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MAVLINK20", "1")

from autopilot_sim.ports import api_port, free_port_plan  # noqa: E402

REPO = Path(__file__).resolve().parent.parent
FIGURES = ("takeoff_s", "rise_s", "settle_s", "overshoot_m", "peak_speed_mps", "peak_tilt_deg", "rtl_s",
           "position_rate_hz")
GOAL_RELATIVE = ("takeoff_s", "rise_s", "overshoot_m", "peak_speed_mps")
GOAL_REL_TOL = 0.15
GOAL_TILT_DEG = 3.0
TAKEOFF_ALT_M = 10.0
ALT_TOL_M = 0.5
STEP_M = 20.0
SETPOINT_PERIOD_S = 0.05  # 20 Hz
STEP_WINDOW_S = 15.0
HOVER_S = 10.0
HOME = (30.2741, 120.1551, 10.0)
# PX4 custom modes: main mode in bits 16-23, AUTO sub mode in 24-31.
PX4_MAIN_AUTO, PX4_MAIN_OFFBOARD, PX4_SUB_RTL = 4, 6, 5
POSITION_ONLY_MASK = 0b0000110111111000  # ignore velocity, acceleration, yaw, yaw rate


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--json", action="store_true", help="print only the JSON result")
    p.add_argument("--speedup", type=float, default=1.0, help="emulator speedup (vehicle times are unaffected)")
    p.add_argument("--seed", type=int, default=1, help="emulator noise seed")
    p.add_argument("--no-noise", action="store_true", help="emulator without its estimator noise")
    p.add_argument("--skip-px4", action="store_true", help="emulator only, even with PX4_SITL_BIN set")
    p.add_argument("--px4-runs", type=int, default=1, help="PX4 flights; each figure is their median")


class Link:
    """A pymavlink connection to one vehicle that keeps vehicle time and records the samples."""

    def __init__(self, url: str, sysid: int, wall_per_vehicle_s: float):
        from pymavlink import mavutil

        self.conn = mavutil.mavlink_connection(url, source_system=255, source_component=190, dialect="common")
        self.m = self.conn.mav
        self.sysid = sysid
        self.wall_scale = wall_per_vehicle_s
        self.t = math.nan  # vehicle time [s]
        self.lpn: list[tuple[float, float, float, float, float, float, float]] = []
        self.att: list[tuple[float, float, float]] = []
        self.landed_state = 0
        self.armed = False
        self.setpoint: tuple[float, float, float] | None = None
        self._sp_sent_t = -math.inf
        self._hb_wall = 0.0
        self._watchers: list[tuple[str, object, list]] = []

    def close(self) -> None:
        self.conn.close()

    def _handle(self, msg) -> None:
        kind = msg.get_type()
        if msg.get_srcSystem() != self.sysid or msg.get_srcComponent() != 1:
            return
        if hasattr(msg, "time_boot_ms"):
            self.t = msg.time_boot_ms / 1000.0
        if kind == "LOCAL_POSITION_NED":
            self.lpn.append((self.t, msg.x, msg.y, msg.z, msg.vx, msg.vy, msg.vz))
        elif kind == "ATTITUDE":
            self.att.append((self.t, msg.roll, msg.pitch))
        elif kind == "EXTENDED_SYS_STATE":
            self.landed_state = msg.landed_state
        elif kind == "HEARTBEAT":
            self.armed = bool(msg.base_mode & 128)
        for want, match, seen in self._watchers:
            if kind == want and match(msg):
                seen.append(msg)

    def _tick(self) -> None:
        now = time.monotonic()
        if now - self._hb_wall > 0.5:
            self.m.heartbeat_send(6, 8, 0, 0, 4)  # MAV_TYPE_GCS, MAV_AUTOPILOT_INVALID
            self._hb_wall = now
        if self.setpoint is not None and not self.t - self._sp_sent_t < SETPOINT_PERIOD_S:
            x, y, z = self.setpoint
            self.m.set_position_target_local_ned_send(int(self.t * 1000) & 0xFFFFFFFF, self.sysid, 1, 1,
                                                      POSITION_ONLY_MASK, x, y, z, 0, 0, 0, 0, 0, 0, 0, 0)
            self._sp_sent_t = self.t

    def pump(self, vehicle_s: float = math.inf, until=None, what: str = "condition") -> None:
        """Read and record messages (streaming the setpoint) for vehicle_s, or until until() holds
        (then vehicle_s is the timeout)."""
        start = self.t
        wall_deadline = time.monotonic() + 30.0 + self.wall_scale * min(vehicle_s, 600.0) * 2.0
        while True:
            if until is not None and until():
                return
            if math.isnan(start):
                start = self.t  # no telemetry yet: the clock starts with the first message
            elif self.t - start >= vehicle_s or time.monotonic() > wall_deadline:
                if until is None:
                    return
                raise TimeoutError(f"timed out waiting for {what}")
            msg = self.conn.recv_match(blocking=True, timeout=0.02)
            if msg is not None:
                self._handle(msg)
            self._tick()

    def _watch(self, kind: str, match) -> list:
        """Messages of `kind` from the vehicle for which match(msg) holds, collected as they come."""
        seen: list = []
        self._watchers.append((kind, match, seen))
        return seen

    def command(self, command: int, *params: float, retry_s: float = 0.0) -> float:
        """COMMAND_LONG until ACCEPTED (retrying rejections for retry_s vehicle seconds); ack time."""
        p = list(params) + [0.0] * (7 - len(params))
        first = self.t
        while True:
            acks = self._watch("COMMAND_ACK", lambda m: m.command == command)
            self.m.command_long_send(self.sysid, 1, command, 0, *p)
            self.pump(20.0, until=lambda acks=acks: bool(acks), what=f"COMMAND_ACK {command}")
            self._watchers.clear()
            if acks[0].result == 0:
                return self.t
            if self.t - first > retry_s:
                raise RuntimeError(f"command {command} refused: result {acks[0].result}")
            self.pump(1.0)

    def set_param(self, name: str, value: float) -> None:
        seen = self._watch("PARAM_VALUE", lambda m: m.param_id == name)
        for _ in range(5):
            self.m.param_set_send(self.sysid, 1, name.encode(), float(value), 9)  # MAV_PARAM_TYPE_REAL32
            self.pump(1.0, until=lambda: bool(seen))
            if seen:
                break
        self._watchers.clear()
        if not seen or abs(seen[-1].param_value - value) > 1e-3:
            raise RuntimeError(f"parameter {name} not set: {seen}")


def _crossing(samples: list[tuple[float, float]], level: float) -> float:
    """Time the signal first reaches level, linearly interpolated between samples."""
    for (t0, v0), (t1, v1) in zip(samples, samples[1:], strict=False):
        if v0 < level <= v1:
            return t0 + (t1 - t0) * (level - v0) / (v1 - v0)
    return math.nan


def _std(values: list[float]) -> float:
    if len(values) < 2:
        return math.nan
    mean = sum(values) / len(values)
    return math.sqrt(sum((v - mean) ** 2 for v in values) / (len(values) - 1))


def fly_profiles(link: Link, label: str) -> dict[str, float]:
    """The three profiles on a connected vehicle standing on the ground; the figures."""
    link.pump(until=lambda: bool(link.lpn) and link.lpn[-1][0] > 1.0, what="telemetry")
    link.set_param("MIS_TAKEOFF_ALT", TAKEOFF_ALT_M)
    link.command(400, 1, retry_s=60.0)  # arm (PX4 refuses until its estimator is ready)
    z_ground = link.lpn[-1][3]
    t_ack = link.command(22, *([math.nan] * 7))
    start = len(link.lpn)

    def at_altitude():
        return any(abs(z_ground - s[3] - TAKEOFF_ALT_M) <= ALT_TOL_M for s in link.lpn[start:])
    link.pump(120.0, until=at_altitude, what="takeoff altitude")
    t_alt = next(s[0] for s in link.lpn[start:] if abs(z_ground - s[3] - TAKEOFF_ALT_M) <= ALT_TOL_M)
    figures = {"takeoff_s": t_alt - t_ack}
    climb = [(round(s[0] - t_ack, 1), round(z_ground - s[3], 2)) for s in link.lpn[start:] if s[0] <= t_alt][::15]
    print(f"{label}: takeoff altitude every 0.5 s from the ACK: {climb}", file=sys.stderr)

    link.pump(HOVER_S)  # hover; the jitter is taken over its last half, once the climb has settled
    hover = [s for s in link.lpn if s[0] > link.t - HOVER_S / 2]
    axes = ("x", "y", "z", "vx", "vy", "vz")
    jitter = {k: round(_std([s[i] for s in hover]), 4) for i, k in enumerate(axes, 1)}
    # Sample-to-sample change: with the std, it gives the noise's correlation time.
    jitter.update({f"d{k}": round(_std([b[i] - a[i] for a, b in zip(hover, hover[1:], strict=False)]), 4)
                   for i, k in enumerate(axes, 1)})
    print(f"{label}: hover jitter of LOCAL_POSITION_NED (last {HOVER_S / 2:g} s): {json.dumps(jitter)}",
          file=sys.stderr)

    x0, y0 = link.lpn[-1][1], link.lpn[-1][2]
    z_sp = z_ground - TAKEOFF_ALT_M
    link.setpoint = (x0, y0, z_sp)
    link.pump(1.0)
    link.command(176, 1, PX4_MAIN_OFFBOARD, 0)
    link.pump(3.0)
    link.setpoint = (x0 + STEP_M, y0, z_sp)
    t_step = link.t
    a_lpn, a_att = len(link.lpn), len(link.att)
    link.pump(STEP_WINDOW_S)
    lpn = [s for s in link.lpn[a_lpn:] if s[0] >= t_step]
    att = [s for s in link.att[a_att:] if s[0] >= t_step]
    progress = [(s[0], s[1] - x0) for s in lpn]
    outside = [t for t, p in progress if abs(p - STEP_M) > 0.05 * STEP_M]
    after = [t for t, _ in progress if not outside or t > outside[-1]]
    figures.update(
        rise_s=_crossing(progress, 0.9 * STEP_M) - _crossing(progress, 0.1 * STEP_M),
        settle_s=(after[0] - t_step) if after else math.nan,
        overshoot_m=max(0.0, max(p for _, p in progress) - STEP_M),
        peak_speed_mps=max(math.hypot(s[4], s[5]) for s in lpn),
        peak_tilt_deg=math.degrees(max(math.acos(min(1.0, math.cos(r) * math.cos(p))) for _, r, p in att)),
        position_rate_hz=(len(lpn) - 1) / (lpn[-1][0] - lpn[0][0]),
    )

    t_rtl = link.command(176, 1, PX4_MAIN_AUTO, PX4_SUB_RTL)
    link.setpoint = None
    link.pump(300.0, until=lambda: link.landed_state == 1 or not link.armed, what="landing after RTL")
    figures["rtl_s"] = link.t - t_rtl
    link.pump(4.0)  # let it disarm
    return {k: round(float(figures[k]), 3) for k in FIGURES}


def run_emulator(speedup: float, noise: bool, seed: int) -> dict[str, float]:
    base, gcs = free_port_plan(1)
    cmd = [sys.executable, "-m", "autopilot_sim", "--vehicles", "1", "--speedup", str(speedup),
           "--api-port-base", str(base), "--gcs-port", str(gcs), "--no-payload", "--quiet", "--seed", str(seed),
           "--home", ",".join(str(v) for v in HOME), *(["--noise"] if noise else [])]
    link = Link(f"udpin:127.0.0.1:{api_port(0, base)}", 1, 1.0 / speedup)
    with tempfile.TemporaryFile("w+") as log:
        proc = subprocess.Popen(cmd, cwd=REPO, stdout=log, stderr=subprocess.STDOUT)
        try:
            return fly_profiles(link, "emulator")
        except Exception:
            log.seek(0)
            print(log.read()[-3000:], file=sys.stderr)
            raise
        finally:
            link.close()
            proc.terminate()
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(timeout=10)


def run_px4(binary: Path) -> dict[str, float]:
    from .px4_sitl import run_px4_fleet

    with tempfile.TemporaryDirectory(prefix="fidelity-px4-") as work, \
            run_px4_fleet(binary, 1, Path(work), HOME) as fleet:
        inst = fleet.instances[0]
        link = Link(f"udpin:127.0.0.1:{inst.offboard_port}", inst.sysid, 1.0)
        try:
            return fly_profiles(link, "px4")
        finally:
            link.close()


def compare(emu: dict[str, float], px4: dict[str, float]) -> tuple[dict[str, float | None], bool]:
    ratio = {k: (round(emu[k] / px4[k], 3) if px4[k] and math.isfinite(px4[k]) else None) for k in FIGURES}
    ok = all(ratio[k] is not None and abs(ratio[k] - 1.0) <= GOAL_REL_TOL for k in GOAL_RELATIVE)
    ok = ok and abs(emu["peak_tilt_deg"] - px4["peak_tilt_deg"]) <= GOAL_TILT_DEG
    return ratio, ok


def run(args: argparse.Namespace) -> int:
    emu = run_emulator(args.speedup, not args.no_noise, args.seed)
    binary = os.environ.get("PX4_SITL_BIN")
    px4 = None
    if binary and not args.skip_px4:
        runs, failures = [], 0
        while len(runs) < max(1, args.px4_runs):
            try:
                runs.append(run_px4(Path(binary)))
            except (TimeoutError, RuntimeError) as exc:  # a loaded machine can stall PX4 SITL (it is not lockstep)
                failures += 1
                print(f"px4 flight failed ({exc}); {failures} so far", file=sys.stderr)
                if failures > args.px4_runs:
                    raise
                continue
            print(f"px4 run {len(runs)}: {json.dumps(runs[-1])}", file=sys.stderr)
        px4 = {k: round(statistics.median(r[k] for r in runs), 3) for k in FIGURES}
    ratio, ok = compare(emu, px4) if px4 else (None, None)
    result = {"emulator": emu, "px4": px4, "ratio": ratio, "within_goal": ok}
    if not args.json:
        for k in FIGURES:
            p = "-" if px4 is None else px4[k]
            print(f"{k:18s} emulator {emu[k]:8.3f}   px4 {p}")
    print(json.dumps(result))
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="uavcluster bench fidelity", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
