"""The parameter protocol from the ground station's side: read, set, list, and put back.

Two rules keep a real autopilot's configuration as its owner left it:
- never send a parameter the component does not have: its list is fetched once (PARAM_REQUEST_LIST,
  lost entries re-read by index) and every set is checked against it;
- a set made for a mission is journaled (the value found before the first change) and
  `restore` writes those values back when the mission is over, since PX4 saves every
  PARAM_SET to its storage.
PX4 encodes integers bytewise in the float field (gcs.px4).
"""

from __future__ import annotations

import asyncio
import logging
import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Protocol

from pymavlink.dialects.v20 import common as mavlink

from .errors import GcsError, ParamError
from .px4 import INT_TYPES, decode_param, encode_param

if TYPE_CHECKING:
    from .ground_control import GroundControl

M = mavlink
log = logging.getLogger("gcs.params")
AUTOPILOT = M.MAV_COMP_ID_AUTOPILOT1
LIST_QUIET_S = 0.5  # the list stream is over once it is silent this long
MISMATCHED_ECHOES = 3  # echoes of another value after as many writes: the vehicle's own answer (e.g. clamped)


def _name(raw) -> str:
    return (raw.decode(errors="replace") if isinstance(raw, bytes | bytearray) else str(raw)).rstrip("\x00")


@dataclass
class ParamList:
    """Every parameter a component reported: name -> MAV_PARAM_TYPE."""

    types: dict[str, int] = field(default_factory=dict)
    count: int = 0


class JournalStore(Protocol):
    """Where journaled originals outlive the process (the service keeps them in its database)."""

    def saved(self, sysid: int, component: int, name: str, value: float | int, param_type: int) -> None: ...
    def restored(self, sysid: int, component: int, name: str) -> None: ...


class Parameters:
    def __init__(self, gcs: GroundControl):
        self.gcs = gcs
        self._lists: dict[tuple[int, int], ParamList] = {}
        self._list_tasks: dict[tuple[int, int], asyncio.Task] = {}
        self._journal: dict[tuple[int, int], dict[str, tuple[float | int, int]]] = {}
        self.store: JournalStore | None = None

    def load_journal(self, entries) -> None:
        """(sysid, component, name, value, param_type) rows a previous process journaled and never put back."""
        for sysid, component, name, value, param_type in entries:
            value = int(value) if param_type in INT_TYPES else float(value)
            self._journal.setdefault((int(sysid), int(component)), {})[name] = (value, int(param_type))

    def journaled_vehicles(self) -> list[int]:
        return sorted({s for (s, _c), names in self._journal.items() if names})

    # -- reading -----------------------------------------------------------------------------------
    def _policy(self, timeout_s: float | None, retries: int | None) -> tuple[float, int]:
        """Per-attempt timeout and resends: the GCS's one policy for one-shot exchanges unless given."""
        return (self.gcs.command_timeout_s if timeout_s is None else timeout_s,
                self.gcs.command_retries if retries is None else retries)

    async def read(self, sysid: int, name: str, component: int = AUTOPILOT, timeout_s: float | None = None,
                   retries: int | None = None):
        """The PARAM_VALUE of one parameter (raises ParamError if it never answers)."""
        timeout_s, retries = self._policy(timeout_s, retries)
        for _ in range(retries + 1):
            fut = self.gcs.expect(sysid, "PARAM_VALUE", lambda p: _name(p.param_id) == name, component=component)
            self.gcs.send(sysid, M.MAVLink_param_request_read_message(sysid, component, name.encode(), -1))
            try:
                return await asyncio.wait_for(fut, timeout_s)
            except TimeoutError:
                continue
        raise ParamError(f"vehicle {sysid}: parameter {name} unknown or not answering")

    async def get(self, sysid: int, name: str, component: int = AUTOPILOT, timeout_s: float | None = None,
                  retries: int | None = None) -> float | int:
        msg = await self.read(sysid, name, component, timeout_s, retries)
        return decode_param(msg.param_value, msg.param_type)

    async def names(self, sysid: int, component: int = AUTOPILOT, timeout_s: float = 20.0) -> ParamList:
        """The component's whole parameter list, fetched once and cached (concurrent callers share it)."""
        key = (sysid, component)
        if key in self._lists:
            return self._lists[key]
        task = self._list_tasks.get(key)
        if task is None:
            task = self._list_tasks[key] = asyncio.ensure_future(self._fetch_list(sysid, component, timeout_s))
        try:
            result = await asyncio.shield(task)
        finally:
            if task.done():
                self._list_tasks.pop(key, None)
        self._lists[key] = result
        return result

    def listed(self, sysid: int, component: int = AUTOPILOT) -> bool:
        """Whether the component's list is fetched (a set needs no list transfer first)."""
        return (sysid, component) in self._lists

    async def fetch_list(self, sysid: int, component: int = AUTOPILOT) -> bool:
        """Fetch the list ahead of need; False (logged) if it did not come whole."""
        try:
            await self.names(sysid, component)
            return True
        except GcsError as exc:  # not answering, or not (yet) reachable
            log.info("%s; fetched again later", exc)
            return False

    async def has(self, sysid: int, name: str, component: int = AUTOPILOT) -> bool:
        try:
            return name in (await self.names(sysid, component)).types
        except ParamError:
            return False

    async def _fetch_list(self, sysid: int, component: int, timeout_s: float) -> ParamList:
        got: dict[int, tuple[str, int]] = {}
        count = [0]
        heard = asyncio.Event()

        def on_value(src: int, msg) -> None:
            if src != sysid or msg.get_type() != "PARAM_VALUE" or msg.get_srcComponent() != component:
                return
            count[0] = max(count[0], int(msg.param_count))
            if 0 <= msg.param_index < 65535:
                got[int(msg.param_index)] = (_name(msg.param_id), int(msg.param_type))
            heard.set()

        unsubscribe = self.gcs.subscribe(on_value, all_components=True)
        deadline = self.gcs.now() + timeout_s
        try:
            self.gcs.send(sysid, M.MAVLink_param_request_list_message(sysid, component))
            while self.gcs.now() < deadline:
                heard.clear()
                try:
                    await asyncio.wait_for(heard.wait(), LIST_QUIET_S)
                    continue
                except TimeoutError:
                    pass
                missing = [i for i in range(count[0]) if i not in got]
                if count[0] and not missing:
                    break
                if not count[0]:
                    self.gcs.send(sysid, M.MAVLink_param_request_list_message(sysid, component))
                for index in missing[:50]:  # re-read what the stream lost, by index
                    self.gcs.send(sysid, M.MAVLink_param_request_read_message(sysid, component, b"", index))
            else:
                raise ParamError(f"vehicle {sysid}: component {component} sent {len(got)} of "
                                 f"{count[0] or '?'} parameters in {timeout_s:g} s")
        finally:
            unsubscribe()
        return ParamList({n: t for n, t in got.values()}, count[0])

    # -- writing -----------------------------------------------------------------------------------
    async def set(self, sysid: int, name: str, value: float | int, component: int = AUTOPILOT,
                  param_type: int | None = None, remember: bool = False, timeout_s: float | None = None,
                  retries: int | None = None) -> float | int:
        """Set and confirm from the echo, resending the PARAM_SET until it comes (a repeated set of the
        same value is harmless). Refused (ParamError) if the component has no such parameter.
        remember: journal the value found before the first change, for `restore`."""
        timeout_s, retries = self._policy(timeout_s, retries)
        plist = await self.names(sysid, component)
        if name not in plist.types:
            raise ParamError(f"vehicle {sysid}: component {component} has no parameter {name}")
        param_type = plist.types[name] if param_type is None else param_type
        journal = self._journal.setdefault((sysid, component), {})
        if remember and name not in journal:
            journal[name] = (await self.get(sysid, name, component, timeout_s, retries), param_type)
            if self.store is not None:
                self.store.saved(sysid, component, name, *journal[name])
        wire = encode_param(value, param_type)
        other_values: list[float | int] = []
        for _ in range(retries + 1):
            fut = self.gcs.expect(sysid, "PARAM_VALUE", lambda p: _name(p.param_id) == name, component=component)
            self.gcs.send(sysid, M.MAVLink_param_set_message(sysid, component, name.encode(), wire, param_type))
            try:
                echo = await asyncio.wait_for(fut, timeout_s)
            except TimeoutError:
                continue
            got = decode_param(echo.param_value, echo.param_type)
            if param_type == M.MAV_PARAM_TYPE_REAL32 and not math.isclose(got, float(value), rel_tol=1e-6,
                                                                          abs_tol=1e-9):
                # One other value can be a late echo of an earlier write (a resend, or the last
                # mission's restore) still on its way; the vehicle's answer to ours comes again.
                other_values.append(got)
                if len(other_values) >= MISMATCHED_ECHOES:
                    raise ParamError(f"vehicle {sysid}: {name} set to {value} but reads back {got}")
                continue
            return got
        if other_values:
            raise ParamError(f"vehicle {sysid}: {name} set to {value} but reads back {other_values[-1]}")
        raise ParamError(f"vehicle {sysid}: no echo setting {name}")

    def journaled(self, sysid: int, component: int = AUTOPILOT) -> dict[str, float | int]:
        return {n: v for n, (v, _t) in self._journal.get((sysid, component), {}).items()}

    async def restore(self, sysid: int, component: int = AUTOPILOT) -> dict[str, str]:
        """Write back every journaled value; returns name -> error for those that failed (kept journaled)."""
        journal = self._journal.get((sysid, component), {})
        failed: dict[str, str] = {}
        for name, (value, param_type) in list(journal.items()):
            try:
                await self.set(sysid, name, value, component, param_type=param_type)
                del journal[name]
                if self.store is not None:
                    self.store.restored(sysid, component, name)
            except ParamError as exc:
                failed[name] = str(exc)
                log.warning("could not restore %s on vehicle %d: %s", name, sysid, exc)
        return failed
