"""Real-time (or sped-up) pacing of the fleet with its MAVLink endpoints, on asyncio.

Each frame: the physics steps of one frame, then what is due on the wire. Sockets are read
by asyncio reader callbacks between frames. When the machine cannot keep up the sim falls
behind real time instead of bursting; `RunStats.realtime_factor` says how far.
"""

from __future__ import annotations

import asyncio
import contextlib
import resource
import signal
import time
from dataclasses import dataclass

from .mavlink_server import SimServer


@dataclass
class RunStats:
    wall_s: float
    sim_s: float
    physics_steps: int
    frames: int
    late_frames: int
    cpu_s: float
    messages_sent: int

    @property
    def realtime_factor(self) -> float:
        return self.sim_s / self.wall_s if self.wall_s > 0 else 0.0

    @property
    def physics_hz(self) -> float:
        return self.physics_steps / self.wall_s if self.wall_s > 0 else 0.0


def _cpu_s() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


class Runner:
    def __init__(self, server: SimServer, speedup: float = 1.0):
        if speedup <= 0:
            raise ValueError("speedup must be positive")
        self.server = server
        self.speedup = speedup
        self._stop = asyncio.Event()

    def stop(self) -> None:
        self._stop.set()

    async def run(self, duration_s: float | None = None, warmup_s: float = 0.0) -> RunStats:
        """Fly until stopped (or for duration_s of wall time); stats exclude the warm-up."""
        loop = asyncio.get_running_loop()
        server, fleet = self.server, self.server.fleet
        for sock in server.sockets():
            loop.add_reader(sock.fileno(), server.on_readable, sock.fileno())
        frame_wall = fleet.frame_dt_s / self.speedup
        start = time.monotonic()
        measure_from = start + warmup_s
        measured = False
        base = dict(wall=start, sim=fleet.time_s, cpu=_cpu_s(), steps=0, frames=0, late=0, sent=0)
        steps = frames = late = 0
        next_frame = start
        try:
            while not self._stop.is_set():
                now = time.monotonic()
                if not measured and now >= measure_from:
                    measured = True
                    base = dict(wall=now, sim=fleet.time_s, cpu=_cpu_s(), steps=steps, frames=frames, late=late,
                                sent=self._sent())
                if duration_s is not None and now - start >= duration_s + warmup_s:
                    break
                steps += fleet.run_frame()
                frames += 1
                server.after_frame()
                next_frame += frame_wall
                delay = next_frame - time.monotonic()
                if delay > 0:
                    with contextlib.suppress(asyncio.TimeoutError):
                        await asyncio.wait_for(self._stop.wait(), delay)
                else:
                    late += 1
                    if delay < -0.2:
                        next_frame = time.monotonic()  # give up on lost time rather than burst
                    await asyncio.sleep(0)  # let the socket readers run
        finally:
            for sock in server.sockets():
                loop.remove_reader(sock.fileno())
        end = time.monotonic()
        return RunStats(
            wall_s=end - base["wall"],
            sim_s=fleet.time_s - base["sim"],
            physics_steps=steps - base["steps"],
            frames=frames - base["frames"],
            late_frames=late - base["late"],
            cpu_s=_cpu_s() - base["cpu"],
            messages_sent=self._sent() - base["sent"],
        )

    def _sent(self) -> int:
        return sum(ep.sent for link in self.server.links for ep in link.endpoints)

    def install_signal_handlers(self) -> None:
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            with contextlib.suppress(NotImplementedError, RuntimeError):
                loop.add_signal_handler(sig, self.stop)
