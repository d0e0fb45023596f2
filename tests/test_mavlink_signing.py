"""MAVLink 2 signing at both ends: the emulator with a key obeys only frames signed with it (as
PX4 does), the ground station signs what it sends and believes only signed frames, the key
store, and SETUP_SIGNING provisioning."""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import secrets
import socket
import stat
import subprocess
import sys

import httpx
import pytest
from pymavlink.dialects.v20 import common as m

from autopilot_sim.cli import add_arguments as sim_arguments
from bench.signing_probe import ARM, ProbeClient, measure_signing
from gcs.errors import CommandError
from gcs.ground_control import GroundControl
from gcs.links import LinkUrl, MavlinkLink
from gcs.signing import (
    EPOCH_2015_S,
    SigningError,
    load_or_create_key_file,
    parse_key,
    setup_signing_message,
    timestamp_now,
)
from tests.sitl import REPO, run_sim, wait_until
from tests.stack import free_tcp_port, officer_token

ACCEPTED = m.MAV_RESULT_ACCEPTED


@pytest.fixture
def key() -> bytes:
    return secrets.token_bytes(32)


def test_a_vehicle_with_a_key_obeys_only_commands_signed_with_it(tmp_path, key):
    with run_sim(tmp_path, extra=["--signing-key", key.hex()]) as sim:
        client = ProbeClient(sim.api_port(0), key)
        other_port = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        other_port.bind(("127.0.0.1", 0))
        try:
            assert client.wait_heartbeat().get_signed()
            captured = client.command_frame(ARM, 1)
            assert client.attempt(captured, ARM) == (ACCEPTED, True)  # the control: a signed ARM works
            assert client.signed_command(ARM, 0) == ACCEPTED
            # PX4 drops these without an answer: no COMMAND_ACK before the marker's, still disarmed.
            assert client.attempt(client.command_frame(ARM, 1, how="unsigned"), ARM) == (None, False)
            assert client.attempt(client.command_frame(ARM, 1, how="forged"), ARM) == (None, False)
            assert client.attempt(captured, ARM, from_sock=other_port) == (None, False)  # replayed
            assert client.attempt(captured, ARM) == (None, False)  # replayed from the first port
            assert client.unsigned_frames_seen == 0
        finally:
            other_port.close()
            client.close()
        # The figure bench faults reports, on the same vehicle.
        figure = measure_signing(sim.api_port(0), key, attempts=1)
        assert figure["signed_control_accepted"]
        assert (figure["unsigned_accepted"], figure["forged_accepted"], figure["replayed_accepted"]) == (0, 0, 0)
        assert "Traceback" not in sim.log()


def test_the_probe_counts_obeyed_commands_on_a_vehicle_without_a_key(tmp_path, key):
    with run_sim(tmp_path) as sim:
        figure = measure_signing(sim.api_port(0), key, attempts=1)
    assert (figure["unsigned_accepted"], figure["forged_accepted"], figure["replayed_accepted"]) == (1, 1, 1)
    assert figure["unsigned_frames_from_vehicle"] > 0


def test_setup_signing_provisions_a_vehicle_once_and_survives_a_restart(tmp_path, key):
    keys = tmp_path / "keys"
    stored = keys / "1" / "mavlink-signing-key.bin"
    with run_sim(tmp_path, extra=["--signing-dir", str(keys)]) as sim:
        client = ProbeClient(sim.api_port(0), key)
        try:
            assert not client.wait_heartbeat().get_signed()
            client.send(client.pack(setup_signing_message(1, 1, key), how="unsigned"))  # trust on first use
            client.messages(lambda msg: msg.get_type() == "HEARTBEAT" and msg.get_signed(), 15.0)
            # Once a key is set, an unsigned SETUP_SIGNING (another key, or a blank one) is refused.
            client.send(client.pack(setup_signing_message(1, 1, bytes(32), 0), how="unsigned"))
            client.send(client.pack(setup_signing_message(1, 1, secrets.token_bytes(32)), how="unsigned"))
            assert client.attempt(client.command_frame(ARM, 1, how="unsigned"), ARM) == (None, False)
            assert client.wait_heartbeat().get_signed()
        finally:
            client.close()
    assert stored.read_bytes()[:32] == key and len(stored.read_bytes()) == 40
    assert stat.S_IMODE(stored.stat().st_mode) == 0o600
    with run_sim(tmp_path, extra=["--signing-dir", str(keys)]) as sim:
        client = ProbeClient(sim.api_port(0), key)
        try:
            assert client.wait_heartbeat().get_signed()
            assert client.attempt(client.command_frame(ARM, 1, how="unsigned"), ARM) == (None, False)
            assert client.signed_command(ARM, 1) == ACCEPTED
            assert client.signed_command(ARM, 0) == ACCEPTED
            # Armed guard: PX4 refuses SETUP_SIGNING while armed, even signed.
            assert client.signed_command(ARM, 1) == ACCEPTED
            client.send(client.pack(setup_signing_message(1, 1, bytes(32), 0)))
            assert client.signed_command(ARM, 0) == ACCEPTED
            assert client.wait_heartbeat().get_signed()
        finally:
            client.close()


async def _arm_and_disarm(url: str, key: bytes | None) -> None:
    gcs = GroundControl()
    await gcs.connect(url, signing_key=key)
    try:
        await gcs.wait_for_vehicles([1], 20.0)
        for action in ("arm", "disarm"):
            out = await gcs.group([1], action)
            if not out[1].ok:
                raise CommandError(1, ARM, None, str(out[1].error))
    finally:
        await gcs.close()


def test_ground_control_with_the_key_commands_end_to_end_and_again_after_a_restart(tmp_path, key):
    with run_sim(tmp_path, extra=["--signing-key", key.hex()]) as sim:
        url = f"udpin://127.0.0.1:{sim.gcs_port}"
        asyncio.run(asyncio.wait_for(_arm_and_disarm(url, key), 60))
        # A restarted service seeds its timestamps from the wall clock again: still newer.
        asyncio.run(asyncio.wait_for(_arm_and_disarm(url, key), 60))
        with pytest.raises(CommandError):  # without the key its commands are dropped
            asyncio.run(asyncio.wait_for(_arm_and_disarm(url, None), 60))


def test_signing_setup_then_the_service_with_the_key_file_commands_the_vehicle(tmp_path):
    key_file = tmp_path / "service.key"
    db = f"sqlite:///{tmp_path / 'svc.db'}"
    with run_sim(tmp_path, extra=["--signing-dir", str(tmp_path / "keys")]) as sim:
        url = f"udpin://127.0.0.1:{sim.gcs_port}"
        setup = subprocess.run([sys.executable, "-m", "api.cli", "gcs", "signing", "setup", "--signing-key-file",
                                str(key_file), "--connect", url, "--vehicles", "1"],
                               cwd=REPO, capture_output=True, text=True, timeout=120)
        assert setup.returncode == 0, setup.stderr
        assert json.loads(setup.stdout.splitlines()[-1]) == {"signing_set_up": {"1": True}}
        assert stat.S_IMODE(key_file.stat().st_mode) == 0o600
        assert (tmp_path / "keys" / "1" / "mavlink-signing-key.bin").read_bytes()[:32] == parse_key(str(key_file))
        token = officer_token(db, "alice", "commander")
        port = free_tcp_port()
        log = open(tmp_path / "service.log", "w")  # noqa: SIM115 - the process writes it until it stops
        service = subprocess.Popen([sys.executable, "-m", "api.cli", "serve", "--port", str(port), "--db", db,
                                    "--connect", url, "--signing-key-file", str(key_file)],
                                   cwd=REPO, stdout=log, stderr=subprocess.STDOUT)
        log.close()
        try:
            base = f"http://127.0.0.1:{port}"

            def ready():
                assert service.poll() is None, (tmp_path / "service.log").read_text()[-3000:]
                try:
                    return httpx.get(f"{base}/healthz", timeout=2.0).json()["vehicles_ready"] >= 1
                except httpx.HTTPError:
                    return False

            wait_until(ready, 60.0, 0.2, "the service hearing the signed vehicle")
            with httpx.Client(base_url=base + "/api/v1", headers={"Authorization": f"Bearer {token}"},
                              timeout=30.0) as api:
                for action in ("arm", "disarm"):
                    r = api.post("/fleet/commands", json={"action": action, "vehicles": [1]})
                    assert r.status_code == 200 and r.json()["outcomes"]["1"]["ok"], r.text
        finally:
            service.terminate()
            service.wait(timeout=20)


# -- the ground station's link, in process -------------------------------------------------------
def _frame(key: bytes, stamp: int, link_id: int = 0, sysid: int = 7) -> bytes:
    """A heartbeat signed with exactly this timestamp (pymavlink's plain counter)."""
    enc = m.MAVLink(None, sysid, 1)
    enc.signing.secret_key, enc.signing.sign_outgoing = key, True
    enc.signing.link_id, enc.signing.timestamp = link_id, stamp
    hb = m.MAVLink_heartbeat_message(m.MAV_TYPE_QUADROTOR, m.MAV_AUTOPILOT_PX4, 1, 0, 3, 3)
    return hb.pack(enc)


def _link(key: bytes) -> tuple[MavlinkLink, list]:
    got = []
    link = MavlinkLink(LinkUrl.parse("udpin://127.0.0.1:0"), lambda _l, msg, addr: got.append(addr), signing_key=key)
    return link, got


def test_a_signed_link_refuses_replays_from_any_port_stale_streams_and_forged_stamps(key):
    link, got = _link(key)
    now = timestamp_now()
    good = _frame(key, now)
    link.datagram(good, ("127.0.0.1", 5000))
    link.datagram(good, ("127.0.0.1", 5001))  # the same frame from a new port
    month_old = now - 30 * 24 * 3600 * 100_000
    link.datagram(_frame(key, month_old, link_id=3), ("127.0.0.1", 5002))
    # A forged frame with a far-future stamp must not advance the stream and lock the sender out.
    forged = bytearray(_frame(key, now + 10**9))
    forged[-1] ^= 0xFF
    link.datagram(bytes(forged), ("127.0.0.1", 5003))
    link.datagram(_frame(key, now + 1), ("127.0.0.1", 5000))
    assert got == [("127.0.0.1", 5000), ("127.0.0.1", 5000)]
    assert link.bad_frames == 3


def test_a_signed_link_hears_a_stream_per_vehicle_component_of_a_large_fleet(key):
    link, got = _link(key)
    now = timestamp_now()
    for sysid in range(1, 41):  # 80 streams: the C library's 16 would shut out vehicle 9 onwards
        for compid in (1, 191):
            enc = m.MAVLink(None, sysid, compid)
            enc.signing.secret_key, enc.signing.sign_outgoing, enc.signing.timestamp = key, True, now
            hb = m.MAVLink_heartbeat_message(m.MAV_TYPE_QUADROTOR, m.MAV_AUTOPILOT_PX4, 1, 0, 3, 3)
            link.datagram(hb.pack(enc), ("127.0.0.1", 6000 + sysid))
    assert len(got) == 80 and link.bad_frames == 0


def test_key_files_are_created_private_and_read_in_every_documented_form(tmp_path, key):
    path = tmp_path / "gcs.key"
    created = load_or_create_key_file(path)
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    assert load_or_create_key_file(path) == created == parse_key(str(path)) == parse_key(created.hex())
    os.chmod(path, 0o644)
    with pytest.raises(SigningError, match="readable by others"):
        load_or_create_key_file(path)
    px4_record = tmp_path / "mavlink-signing-key.bin"
    px4_record.write_bytes(key + (1234).to_bytes(8, "little"))
    assert parse_key(str(px4_record)) == key
    (tmp_path / "bad.key").write_text("not a key")
    for bad in ("zz" * 32, str(tmp_path / "missing.key"), str(tmp_path / "bad.key")):
        with pytest.raises(SigningError):
            parse_key(bad)
    parser = argparse.ArgumentParser()
    sim_arguments(parser)
    with pytest.raises(SystemExit):
        parser.parse_args(["--signing-key", "00" * 31])
    assert timestamp_now(EPOCH_2015_S + 1.0) == 100_000
