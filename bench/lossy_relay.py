"""A lossy UDP relay between the emulator's GCS links and the service's GCS port.

    vehicle k's GCS socket --> relay.port --(one upstream socket per vehicle address)--> service
    vehicle k's GCS socket <-- relay.port <-------------------------------------------- service

Each datagram is dropped with `loss` probability in its direction, and the others are delayed by
a uniform jitter (so they may arrive reordered, as on a real radio link). One seeded RNG makes a
run repeatable for the same order of arrivals. Every vehicle source address gets its own upstream
socket, so the service sees one peer per vehicle (as without the relay) and its replies route back
to the vehicle that sent to that socket.

    python -m bench.lossy_relay --listen 14550 --to 127.0.0.1:14551 --loss 0.3 --jitter-ms 100
"""

from __future__ import annotations

import argparse
import heapq
import json
import random
import selectors
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

MAX_DATAGRAM = 65535
TO_SERVICE, TO_VEHICLE = "to_service", "to_vehicle"


@dataclass
class DirectionCounters:
    received: int = 0
    dropped: int = 0  # by the loss draw
    blocked: int = 0  # by the `block` filter (a targeted fault)
    delivered: int = 0


@dataclass
class RelayStats:
    directions: dict[str, DirectionCounters] = field(
        default_factory=lambda: {TO_SERVICE: DirectionCounters(), TO_VEHICLE: DirectionCounters()})
    vehicle_addresses: int = 0

    def as_dict(self) -> dict:
        return {"vehicle_addresses": self.vehicle_addresses,
                **{d: vars(c).copy() for d, c in self.directions.items()}}


def _socket(host: str, port: int) -> socket.socket:
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    # A large receive buffer: a burst (a parameter list, many vehicles) must not overflow the
    # kernel's queue while the thread sleeps, or the relay would lose more than it is told to.
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
    sock.bind((host, port))
    sock.setblocking(False)
    return sock


class LossyRelay:
    """Runs in one background thread; `with LossyRelay(...) as relay:` starts and stops it."""

    def __init__(self, upstream: tuple[str, int], loss: float = 0.3, jitter_s: tuple[float, float] = (0.0, 0.1),
                 seed: int = 0, listen_port: int = 0, host: str = "127.0.0.1"):
        if not 0.0 <= loss < 1.0:
            raise ValueError(f"loss must be in [0, 1), got {loss}")
        low, high = jitter_s
        if not 0.0 <= low <= high:
            raise ValueError(f"jitter must satisfy 0 <= low <= high, got {jitter_s}")
        self.upstream, self.loss, self.jitter_s, self.host = upstream, loss, (low, high), host
        self.rng = random.Random(seed)
        self.stats = RelayStats()
        self._listen = _socket(host, listen_port)
        self.port: int = self._listen.getsockname()[1]
        self._upstream_of: dict[tuple[str, int], socket.socket] = {}  # vehicle address -> its upstream socket
        self._vehicle_of: dict[socket.socket, tuple[str, int]] = {}
        self._due: list[tuple[float, int, socket.socket, bytes, tuple[str, int], str]] = []
        self._seq = 0
        self._selector = selectors.DefaultSelector()
        self._selector.register(self._listen, selectors.EVENT_READ)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        # block(direction, datagram) -> True drops it before the loss draw: a targeted fault (one
        # vehicle's commands, one message type); settable while the relay runs.
        self.block: Callable[[str, bytes], bool] | None = None

    # -- lifecycle -------------------------------------------------------------------------------
    def start(self) -> LossyRelay:
        self._thread = threading.Thread(target=self._run, name=f"lossy-relay-{self.port}", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
        for sock in [self._listen, *self._vehicle_of]:
            sock.close()
        self._selector.close()

    def __enter__(self) -> LossyRelay:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    # -- relaying --------------------------------------------------------------------------------
    def _upstream_socket(self, vehicle: tuple[str, int]) -> socket.socket:
        sock = self._upstream_of.get(vehicle)
        if sock is None:
            sock = _socket(self.host, 0)
            self._upstream_of[vehicle] = sock
            self._vehicle_of[sock] = vehicle
            self._selector.register(sock, selectors.EVENT_READ)
            self.stats.vehicle_addresses = len(self._upstream_of)
        return sock

    def _schedule(self, out: socket.socket, data: bytes, dest: tuple[str, int], direction: str) -> None:
        counters = self.stats.directions[direction]
        counters.received += 1
        block = self.block
        if block is not None and block(direction, data):
            counters.blocked += 1
            return
        if self.rng.random() < self.loss:
            counters.dropped += 1
            return
        delay = self.rng.uniform(*self.jitter_s)
        self._seq += 1
        heapq.heappush(self._due, (time.monotonic() + delay, self._seq, out, data, dest, direction))

    def _deliver_due(self) -> None:
        now = time.monotonic()
        while self._due and self._due[0][0] <= now:
            _t, _seq, out, data, dest, direction = heapq.heappop(self._due)
            try:
                out.sendto(data, dest)
                self.stats.directions[direction].delivered += 1
            except OSError:  # the far end is not up (ICMP refused): UDP loses it, so do we
                pass

    def _read(self, sock: socket.socket) -> None:
        while True:
            try:
                data, addr = sock.recvfrom(MAX_DATAGRAM)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:  # ICMP port unreachable from an earlier send: not this datagram's fault
                continue
            if sock is self._listen:
                self._schedule(self._upstream_socket(addr), data, self.upstream, TO_SERVICE)
            else:
                self._schedule(self._listen, data, self._vehicle_of[sock], TO_VEHICLE)

    def _run(self) -> None:
        while not self._stop.is_set():
            timeout = 0.05 if not self._due else min(max(self._due[0][0] - time.monotonic(), 0.0), 0.05)
            for key, _events in self._selector.select(timeout):
                self._read(key.fileobj)
            self._deliver_due()


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(prog="python -m bench.lossy_relay", description=__doc__.split("\n\n")[0])
    p.add_argument("--listen", type=int, required=True, help="UDP port the emulator's GCS links send to")
    p.add_argument("--to", required=True, help="host:port of the service's GCS link")
    p.add_argument("--loss", type=float, default=0.3, help="drop probability in each direction")
    p.add_argument("--jitter-ms", type=float, default=100.0, help="uniform delay 0..this per datagram")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--report-s", type=float, default=10.0, help="print the counters this often (JSON lines)")
    args = p.parse_args(argv)
    host, _, port = args.to.rpartition(":")
    relay = LossyRelay((host or "127.0.0.1", int(port)), args.loss, (0.0, args.jitter_ms / 1e3), args.seed,
                       listen_port=args.listen)
    with relay:
        print(json.dumps({"event": "ready", "listen": relay.port, "to": args.to}), flush=True)
        try:
            while True:
                time.sleep(args.report_s)
                print(json.dumps(relay.stats.as_dict()), flush=True)
        except KeyboardInterrupt:
            pass


if __name__ == "__main__":
    main()
