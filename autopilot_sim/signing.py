"""MAVLink 2 signing of one emulated vehicle, as PX4 does it (src/modules/mavlink/mavlink_sign_control.cpp,
docs/en/mavlink/message_signing.md of PX4 main, where MAV_SIGN_CFG is gone and the key's presence
is the switch):

- no key: nothing is signed and everything is accepted;
- a key: every link (USB included) signs what it sends and drops what is not signed with the
  key, except HEARTBEAT and RADIO_STATUS (PX4's unsigned_messages; ADSB_VEHICLE and COLLISION
  only on a traffic-receiver link, which the emulator has none of). A dropped frame gets no
  answer and is not forwarded. Replay protection is one table of (link id, system, component)
  streams for the whole vehicle, so a frame signed for one link cannot be replayed on another;
- SETUP_SIGNING is taken on any link when it is broadcast or addressed to the autopilot
  (component 1): unsigned only while no key is set (trust on first use), refused while armed,
  a blank key (zeros, timestamp 0) turns signing off, and it is never forwarded. The key and
  timestamp are stored like PX4's /mavlink/mavlink-signing-key.bin (32-byte key, then the
  timestamp, little-endian), in DIR/<sysid>/ when the emulator has a --signing-dir.

Outgoing stamps are never below the stored timestamp and follow wall time (PX4's signing
storage reconciles the stored value with its current time), so a GCS that seeds its own from
wall time accepts the vehicle's new streams, and a restarted emulator's frames are newer than
its last ones.
"""

from __future__ import annotations

import logging
import os
from pathlib import Path

from gcs.signing import KEY_LEN, M, new_signing, set_key, timestamp_now

log = logging.getLogger("autopilot_sim.signing")

UNSIGNED_ALLOWED = frozenset({M.MAVLINK_MSG_ID_HEARTBEAT, M.MAVLINK_MSG_ID_RADIO_STATUS})
KEY_FILE = "mavlink-signing-key.bin"


class VehicleSigning:
    """The signing state of one vehicle, shared by all its links."""

    def __init__(self, sysid: int, key: bytes | None = None, store_dir: str | Path | None = None):
        self.sysid = sysid
        self.path = Path(store_dir) / str(sysid) / KEY_FILE if store_dir is not None else None
        stored_key, stored_stamp = self._load()
        if key is not None:  # given at start: like writing the key onto the vehicle's SD card
            stored_key, stored_stamp = key, max(stored_stamp, timestamp_now())
            self._store(key, stored_stamp)
        self.key = stored_key
        self._initial_stamp = stored_stamp
        self.streams: dict[tuple[int, int, int], int] = {}
        self._links: list[M.MAVLinkSigning] = []
        self.setups_accepted = 0
        self.setups_refused = 0

    @property
    def active(self) -> bool:
        return self.key is not None

    def link_signing(self, link_id: int) -> M.MAVLinkSigning:
        """The signing state of one of the vehicle's links (PX4: link id = MAVLink instance)."""
        s = new_signing(self.key, link_id, self._initial_stamp)
        s.stream_timestamps = self.streams
        s.allow_unsigned_callback = self._accept_unsigned
        self._links.append(s)
        return s

    def _accept_unsigned(self, _mav, msgid: int) -> bool:
        return self.key is None or msgid in UNSIGNED_ALLOWED

    def setup(self, msg: M.MAVLink_setup_signing_message, armed: bool) -> str | None:
        """Apply a SETUP_SIGNING addressed to this vehicle; the reason it was refused, or None."""
        key = bytes(msg.secret_key)
        blank = msg.initial_timestamp == 0 and key == bytes(KEY_LEN)
        if armed:
            reason = "vehicle armed"
        elif self.active and not msg.get_signed():
            reason = "signing is active: SETUP_SIGNING must be signed with the current key"
        elif not self._store(key, msg.initial_timestamp):
            reason = "key storage failed"
        else:
            reason = None
        if reason is not None:
            self.setups_refused += 1
            log.warning("vehicle %d: SETUP_SIGNING refused (%s)", self.sysid, reason)
            return reason
        self.key = None if blank else key
        for s in self._links:
            set_key(s, self.key)
            s.timestamp = msg.initial_timestamp
        self.setups_accepted += 1
        return None

    # -- storage (PX4's 40-byte record) ----------------------------------------------------------
    def _load(self) -> tuple[bytes | None, int]:
        if self.path is None or not self.path.exists():
            return None, 0
        data = self.path.read_bytes()
        if len(data) < KEY_LEN + 8:
            log.error("vehicle %d: signing key storage %s is invalid; signing stays off", self.sysid, self.path)
            return None, 0
        key, stamp = data[:KEY_LEN], int.from_bytes(data[KEY_LEN:KEY_LEN + 8], "little")
        if stamp == 0 and key == bytes(KEY_LEN):
            return None, 0  # an explicit 'signing off' record
        return key, stamp

    def _store(self, key: bytes, stamp: int) -> bool:
        if self.path is None:
            return True
        try:
            self.path.parent.mkdir(mode=0o700, parents=True, exist_ok=True)
            tmp = self.path.with_suffix(".tmp")
            fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
            with os.fdopen(fd, "wb") as f:
                f.write(key + stamp.to_bytes(8, "little"))
            tmp.replace(self.path)  # a crash mid-write leaves the old record, as PX4's rename does
        except OSError as exc:
            log.error("vehicle %d: cannot store the signing key in %s: %s", self.sysid, self.path, exc)
            return False
        return True
