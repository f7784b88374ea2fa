"""The MAVLink mission protocol: one store and one transfer state machine per mission type.

Modelled on MAVProxy's mission_item_protocol module (and ArduPilot's
MissionItemProtocol): :class:`MissionItemProtocol` runs upload, partial
write, download, clear and the final ACK for one MAV_MISSION_TYPE, and
:class:`WaypointProtocol`, :class:`FenceProtocol` and :class:`RallyProtocol`
say what differs per type. :class:`MissionProtocols` routes each message to
the type it names. Per the spec:

- upload: MISSION_COUNT, then MISSION_REQUEST_INT (or MISSION_REQUEST) for
  each item, MISSION_ACK; partial write with MISSION_WRITE_PARTIAL_LIST;
  re-requests and a give-up timeout that leaves the old items intact;
- download: stateless (every request is answered from the store), so a
  client's retries are trivially right;
- clear, of one type or of all.

Transfer state is per link (``link.uploads``, ``link.completed``,
``link.pending_acks``, ``link.prefers_int``): every client is served on its
own. Items are stored as MISSION_ITEM_INT carries them (x, y int 1e7 degrees
for global frames).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, replace

from pymavlink.dialects.v20 import ardupilotmega as mavlink

__all__ = ["Item", "MissionUpload", "MissionItemProtocol", "WaypointProtocol", "FenceProtocol",
           "RallyProtocol", "MissionProtocols", "item_from_msg", "route_items", "targets_us",
           "GLOBAL_FRAMES", "ITEM_RETRY_MAX_S", "ITEM_RETRY_MIN_S", "TRANSFER_GIVE_UP_S",
           "ACK_REPEATS_S"]

M = mavlink

GLOBAL_FRAMES = {M.MAV_FRAME_GLOBAL, M.MAV_FRAME_GLOBAL_RELATIVE_ALT, M.MAV_FRAME_GLOBAL_INT,
                 M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, M.MAV_FRAME_GLOBAL_TERRAIN_ALT,
                 M.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT}
#: a receiving transfer re-requests an item after this long without it (wall s)
#: The spec's 250 ms per item; on a fast link less is enough, so we adapt to
#: the link's measured turnaround and keep 250 ms as the ceiling.
ITEM_RETRY_MAX_S = 0.25
ITEM_RETRY_MIN_S = 0.03
#: and gives the transfer up after this long without progress (old mission kept)
TRANSFER_GIVE_UP_S = 5.0
#: the final MISSION_ACK of an upload is repeated after these delays (wall s) unless a new
#: transfer starts: a lost final ACK otherwise leaves the sender waiting until it gives up
#: (MAVSDK does not resend the last item), so one lost message would fail a whole upload.
ACK_REPEATS_S = (0.04, 0.12)
#: strict: on download ArduPilot reports the float frame of an INT frame it was sent
FLOAT_FRAME = {M.MAV_FRAME_GLOBAL_INT: M.MAV_FRAME_GLOBAL,
               M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT: M.MAV_FRAME_GLOBAL_RELATIVE_ALT,
               M.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT: M.MAV_FRAME_GLOBAL_TERRAIN_ALT}
#: ArduPlane keeps a NAV_WAYPOINT's acceptance radius and pass-by distance in one byte each
#: (whole metres) and no hold time
WP_BYTE_MAX = 255
#: what a request for a type the autopilot does not store gets back (MISSION_ACK result);
#: requests for items of such a type find none, hence the sequence errors
UNKNOWN_TYPE_REPLY = {
    "MISSION_REQUEST_LIST": M.MAV_MISSION_UNSUPPORTED,
    "MISSION_COUNT": M.MAV_MISSION_UNSUPPORTED,
    "MISSION_WRITE_PARTIAL_LIST": M.MAV_MISSION_UNSUPPORTED,
    "MISSION_CLEAR_ALL": M.MAV_MISSION_UNSUPPORTED,
    "MISSION_REQUEST_PARTIAL_LIST": M.MAV_MISSION_ERROR,
    "MISSION_REQUEST": M.MAV_MISSION_INVALID_SEQUENCE,
    "MISSION_REQUEST_INT": M.MAV_MISSION_INVALID_SEQUENCE,
}


@dataclass(frozen=True)
class Item:
    """One stored mission item, as MISSION_ITEM_INT carries it (x, y int 1e7 deg for global frames)."""

    seq: int
    frame: int
    command: int
    current: int
    autocontinue: int
    param1: float
    param2: float
    param3: float
    param4: float
    x: int
    y: int
    z: float
    mission_type: int = M.MAV_MISSION_TYPE_MISSION


def item_from_msg(m) -> Item:
    """Item from MISSION_ITEM_INT or MISSION_ITEM (float degrees -> 1e7 ints for global frames)."""
    if m.get_type() == "MISSION_ITEM" and m.frame in GLOBAL_FRAMES:
        x, y = int(round(m.x * 1e7)), int(round(m.y * 1e7))
    else:
        x, y = int(round(m.x)), int(round(m.y))
    return Item(m.seq, m.frame, m.command, m.current, m.autocontinue, m.param1, m.param2,
                m.param3, m.param4, x, y, float(m.z), getattr(m, "mission_type", M.MAV_MISSION_TYPE_MISSION))


def route_items(home_geo, route, to_geo, alt: float) -> list[Item]:
    """A mission flying ``route`` (ENU m waypoints) at ``alt`` (m above home).

    Item 0 is home (``home_geo``: lat, lon deg, alt m AMSL), as ArduPilot stores it;
    ``to_geo(x, y)`` gives (lat deg, lon deg, alt m) of an ENU point.
    """
    lat, lon, home_alt = home_geo
    items = [Item(0, M.MAV_FRAME_GLOBAL, M.MAV_CMD_NAV_WAYPOINT, 1, 1, 0, 0, 0, 0,
                  int(round(lat * 1e7)), int(round(lon * 1e7)), home_alt)]
    for i, (x, y) in enumerate(route, start=1):
        la, lo, _ = to_geo(x, y)
        items.append(Item(i, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, M.MAV_CMD_NAV_WAYPOINT, 0, 1,
                          0, 0, 0, 0, int(round(la * 1e7)), int(round(lo * 1e7)), alt))
    return items


def targets_us(m) -> bool:
    """True if ``m`` is addressed to the autopilot (system 1, component 1) or broadcast."""
    ts = getattr(m, "target_system", 1)
    tc = getattr(m, "target_component", 1)
    return ts in (0, 1) and tc in (0, 1)


def item_message(mav, it: Item, m, as_int: bool):
    """MISSION_ITEM_INT (or MISSION_ITEM, float degrees) of a stored item, to the sender of ``m``."""
    ts, tc = m.get_srcSystem(), m.get_srcComponent()
    cur = it.current      # as stored: a download gives back what was uploaded
    if as_int:
        return mav.mission_item_int_encode(ts, tc, it.seq, it.frame, it.command, cur, it.autocontinue,
                                           it.param1, it.param2, it.param3, it.param4, it.x, it.y,
                                           it.z, it.mission_type)
    g = it.frame in GLOBAL_FRAMES
    return mav.mission_item_encode(ts, tc, it.seq, it.frame, it.command, cur, it.autocontinue,
                                   it.param1, it.param2, it.param3, it.param4,
                                   it.x / 1e7 if g else float(it.x), it.y / 1e7 if g else float(it.y),
                                   it.z, it.mission_type)


def validate(items) -> int | None:
    """The MAV_MISSION_RESULT refusing ``items`` (coordinates out of range, non-finite
    values), or None if they can be stored."""
    for it in items:
        if it.frame in GLOBAL_FRAMES and not (it.x == 0 and it.y == 0):
            if not (-900_000_000 <= it.x <= 900_000_000 and -1_800_000_000 <= it.y <= 1_800_000_000):
                return M.MAV_MISSION_INVALID_PARAM5_X if abs(it.x) > 900_000_000 else M.MAV_MISSION_INVALID_PARAM6_Y
        if not all(math.isfinite(v) or math.isnan(v) for v in (it.param1, it.param2, it.param3, it.param4)):
            return M.MAV_MISSION_INVALID_PARAM1
        if not math.isfinite(it.z):
            return M.MAV_MISSION_INVALID_PARAM7
    return None


def _wp_byte(v: float) -> float:
    """A NAV_WAYPOINT metre value as ArduPlane stores it: truncated to 0..255."""
    if not math.isfinite(v) or v <= 0:
        return 0.0
    return float(min(WP_BYTE_MAX, int(v)))


@dataclass
class MissionUpload:
    """One transfer into the autopilot on one link."""

    mission_type: int
    count: int
    start: int = 0                       # first seq (partial writes)
    items: dict = None
    next_seq: int = 0
    use_int: bool = True
    last_tx: float = 0.0                 # wall s
    last_progress: float = 0.0           # wall s
    retries: int = 0
    peer: tuple = (0, 0)                 # (system, component) of the uploading client


class MissionItemProtocol:
    """The store of one mission type and its side of every transfer.

    Subclasses set the type, the capacity and the parameter that counts the
    items, and may change what a download shows and what follows a store.
    ``now()`` is the wall clock (s) the protocol's timeouts run on;
    ``on_change()`` is called after the store changes (the *_TOTAL parameters).
    """

    mission_type: int
    #: largest store this type takes (ArduPlane with a 32k storage holds ~700 mission items)
    capacity: int
    #: the parameter that counts this type's stored items
    total_param: str

    def __init__(self, mav, now, stats: dict, give_up_s: float = TRANSFER_GIVE_UP_S,
                 plain_requests: bool = True, on_change=None):
        self.mav = mav
        self.now = now
        self.stats = stats
        #: a stalled upload is dropped after this long without progress (wall s)
        self.give_up_s = give_up_s
        #: ask for upload items with plain MISSION_REQUEST, as ArduPilot does
        self.plain_requests = plain_requests
        self.on_change = on_change or (lambda: None)
        self.items: list[Item] = []

    # -- what the subclasses change ------------------------------------------
    def items_for_download(self) -> list[Item]:
        """The stored items as a download returns them."""
        return list(self.items)

    def stored(self) -> None:
        """After a transfer has replaced the items (the final ACK is already sent)."""

    def cleared(self) -> None:
        """After MISSION_CLEAR_ALL emptied the store (before its ACK)."""

    def item_outside_transfer(self, link, m) -> None:
        """A MISSION_ITEM(_INT) of this type that belongs to no upload on ``link``."""

    # -- replies ---------------------------------------------------------------
    def ack(self, link, m, result: int) -> None:
        """MISSION_ACK ``result`` (MAV_MISSION_RESULT) to the sender of ``m``."""
        link.send(self.mav.mission_ack_encode(m.get_srcSystem(), m.get_srcComponent(), result,
                                              self.mission_type))

    def _request_next(self, link, up: MissionUpload, peer) -> None:
        up.last_tx = self.now()
        if up.use_int:
            link.send(self.mav.mission_request_int_encode(peer[0], peer[1], up.next_seq, up.mission_type))
        else:
            link.send(self.mav.mission_request_encode(peer[0], peer[1], up.next_seq, up.mission_type))

    def _begin_upload(self, link, m, count: int, start: int) -> None:
        now = self.now()
        up = MissionUpload(self.mission_type, count, start, {}, start,
                           link.prefers_int and not self.plain_requests, now, now, 0)
        up.peer = (m.get_srcSystem(), m.get_srcComponent())
        link.uploads[self.mission_type] = up
        self._request_next(link, up, up.peer)

    # -- download --------------------------------------------------------------
    def request_list(self, link, m) -> None:
        """MISSION_REQUEST_LIST: the count of stored items."""
        # the peer has moved on to another transfer: it had our final ACK
        link.pending_acks = []
        link.send(self.mav.mission_count_encode(m.get_srcSystem(), m.get_srcComponent(),
                                                len(self.items), self.mission_type))

    def request_partial_list(self, link, m) -> None:
        """MISSION_REQUEST_PARTIAL_LIST: items start..end (end -1: to the last) at once."""
        items = self.items_for_download()
        end = len(items) - 1 if m.end_index < 0 else min(m.end_index, len(items) - 1)
        if m.start_index < 0 or m.start_index > end:
            self.ack(link, m, M.MAV_MISSION_ERROR)
            return
        for seq in range(m.start_index, end + 1):
            link.send(item_message(self.mav, items[seq], m, True))

    def request_item(self, link, m, as_int: bool) -> None:
        """MISSION_REQUEST_INT (``as_int``) or MISSION_REQUEST: one stored item."""
        if link.uploads.get(self.mission_type) is not None:
            return     # a request from a peer that is also uploading to us: not ours to answer
        items = self.items_for_download()
        if not 0 <= m.seq < len(items):
            self.ack(link, m, M.MAV_MISSION_INVALID_SEQUENCE)
            return
        link.send(item_message(self.mav, items[m.seq], m, as_int))

    # -- upload ----------------------------------------------------------------
    def count(self, link, m) -> None:
        """MISSION_COUNT: a new upload of ``m.count`` items (0: store none)."""
        # a new transfer, of any type: the peer had our last final ACK (repeated
        # into the next transfer, a mission ACK broke MAVSDK's geofence upload
        # that followed it within 120 ms: PROTOCOL_ERROR, 1 run in 5)
        link.pending_acks = []
        if m.count > self.capacity:
            self.ack(link, m, M.MAV_MISSION_NO_SPACE)
            return
        if m.count == 0:
            link.uploads.pop(self.mission_type, None)
            self._commit(link, m, [], 0)
            return
        old = link.uploads.get(self.mission_type)
        if old is not None and old.count == m.count and old.next_seq == 0 and old.start == 0:
            # the peer resent its count: our first request was lost
            self._request_next(link, old, (m.get_srcSystem(), m.get_srcComponent()))
            return
        self._begin_upload(link, m, m.count, 0)

    def write_partial_list(self, link, m) -> None:
        """MISSION_WRITE_PARTIAL_LIST: an upload replacing stored items start..end."""
        end = m.end_index if m.end_index >= 0 else m.start_index
        if not (0 <= m.start_index <= end < len(self.items)):
            self.ack(link, m, M.MAV_MISSION_ERROR)
            return
        link.pending_acks = []            # a new transfer: see count()
        self._begin_upload(link, m, end - m.start_index + 1, m.start_index)

    def item(self, link, m) -> None:
        """MISSION_ITEM_INT or MISSION_ITEM: the next item of an upload."""
        mtype = self.mission_type
        up = link.uploads.get(mtype)
        if up is None:
            done = link.completed.get(mtype)
            if done is not None and m.seq == done[0] and self.now() - done[2] < self.give_up_s:
                # the peer resent its last item: our MISSION_ACK was lost, say it again
                self.ack(link, m, done[1])
                return
            self.item_outside_transfer(link, m)
            return
        if m.seq != up.next_seq:
            if m.seq < up.next_seq:
                return        # a duplicate of one we have: our request for the next is on its way
            self._request_next(link, up, up.peer)
            return
        now = self.now()
        link.note_turnaround(now - up.last_tx)
        up.items[m.seq] = item_from_msg(m)
        up.next_seq += 1
        up.last_progress = now
        up.retries = 0
        if up.next_seq < up.start + up.count:
            self._request_next(link, up, up.peer)
            return
        del link.uploads[mtype]
        if up.start == 0:
            new = [replace(up.items[i], seq=i, mission_type=mtype) for i in range(up.count)]
        else:
            new = list(self.items)
            for i, it in up.items.items():
                new[i] = replace(it, seq=i, mission_type=mtype)
        self._commit(link, m, new, up.count)

    def _commit(self, link, m, new: list[Item], count: int) -> None:
        mtype = self.mission_type
        bad = validate(new)
        link.completed[mtype] = (m.seq if count else -1,
                                 M.MAV_MISSION_ACCEPTED if bad is None else bad, self.now())
        if bad is not None:
            self.ack(link, m, bad)
            return
        self.items = new
        self.on_change()
        self.stats["uploads"] += 1
        self.ack(link, m, M.MAV_MISSION_ACCEPTED)
        now = self.now()
        link.pending_acks = [p for p in link.pending_acks if p[2] != mtype] + [
            (now + d, (m.get_srcSystem(), m.get_srcComponent()), mtype) for d in ACK_REPEATS_S]
        self.stored()

    def poll_upload(self, link, up: MissionUpload, now: float) -> None:
        """Re-request an overdue item of ``up``, or give the upload up (``now``: wall s)."""
        if now - up.last_progress > self.give_up_s:
            del link.uploads[up.mission_type]
            self.stats["uploads_failed"] += 1
            link.send(self.mav.mission_ack_encode(up.peer[0], up.peer[1],
                                                  M.MAV_MISSION_OPERATION_CANCELLED, up.mission_type))
        elif now - up.last_tx > link.retry_interval():
            up.retries += 1
            self.stats["upload_retries"] += 1
            self._request_next(link, up, up.peer)


class WaypointProtocol(MissionItemProtocol):
    """The flight plan (MAV_MISSION_TYPE_MISSION); item 0 is home.

    ``executor`` flies it: told when the plan is stored or cleared, given
    guided-mode items, and asked for the home a download puts in item 0.
    """

    mission_type = M.MAV_MISSION_TYPE_MISSION
    capacity = 1000
    total_param = "MIS_TOTAL"

    def __init__(self, *args, strict: bool = False, executor=None, **kw):
        super().__init__(*args, **kw)
        #: strict: INT frames are downloaded as their float frames, as ArduPlane does
        self.strict = strict
        self.executor = executor

    def items_for_download(self) -> list[Item]:
        """The plan as ArduPlane gives it back: item 0 is the current home (frame GLOBAL,
        not current); NAV_WAYPOINT without hold time (param1 0), its acceptance radius
        and pass-by distance in whole metres up to 255; strict: INT frames reported as
        their float frames."""
        items = list(self.items)
        if not items:
            return items
        lat, lon, alt = self.executor.home_geo
        items[0] = replace(items[0], frame=M.MAV_FRAME_GLOBAL, current=0, x=int(round(lat * 1e7)),
                           y=int(round(lon * 1e7)), z=alt)
        for i, it in enumerate(items):
            if it.command == M.MAV_CMD_NAV_WAYPOINT:
                it = replace(it, param1=0.0, param2=_wp_byte(it.param2), param3=_wp_byte(it.param3))
            if self.strict and it.frame in FLOAT_FRAME:
                it = replace(it, frame=FLOAT_FRAME[it.frame])
            items[i] = it
        return items

    def stored(self) -> None:
        self.executor.mission_stored()

    def cleared(self) -> None:
        self.executor.mission_cleared()

    def item_outside_transfer(self, link, m) -> None:
        # ArduPilot's guided-mode shortcuts: current 2 flies to the item, 3 changes altitude
        if m.current == 2:
            self.executor.guided_item(item_from_msg(m))
            self.ack(link, m, M.MAV_MISSION_ACCEPTED)
        elif m.current == 3:
            self.ack(link, m, M.MAV_MISSION_ACCEPTED)   # a constant-altitude stub has nothing to change


class FenceProtocol(MissionItemProtocol):
    """Geofence items (MAV_MISSION_TYPE_FENCE): stored and given back, not enforced."""

    mission_type = M.MAV_MISSION_TYPE_FENCE
    capacity = 500
    total_param = "FENCE_TOTAL"


class RallyProtocol(MissionItemProtocol):
    """Rally points (MAV_MISSION_TYPE_RALLY): stored and given back, not flown to."""

    mission_type = M.MAV_MISSION_TYPE_RALLY
    capacity = 100
    total_param = "RALLY_TOTAL"


#: message -> what it asks of the protocol of its type
_HANDLERS = {
    "MISSION_REQUEST_LIST": MissionItemProtocol.request_list,
    "MISSION_REQUEST_PARTIAL_LIST": MissionItemProtocol.request_partial_list,
    "MISSION_REQUEST_INT": lambda p, link, m: p.request_item(link, m, True),
    "MISSION_REQUEST": lambda p, link, m: p.request_item(link, m, False),
    "MISSION_COUNT": MissionItemProtocol.count,
    "MISSION_WRITE_PARTIAL_LIST": MissionItemProtocol.write_partial_list,
    "MISSION_ITEM_INT": MissionItemProtocol.item,
    "MISSION_ITEM": MissionItemProtocol.item,
}


class MissionProtocols(Mapping):
    """The mission, fence and rally protocols behind one autopilot.

    As a mapping: MAV_MISSION_TYPE -> that type's stored items (a list of
    :class:`Item`). ``params`` gets the *_TOTAL counts after every change.
    """

    def __init__(self, mav, now, stats: dict, params: dict, give_up_s: float = TRANSFER_GIVE_UP_S,
                 plain_requests: bool = True, strict: bool = False):
        self.mav = mav
        self.now = now
        self.params = params
        kw = dict(give_up_s=give_up_s, plain_requests=plain_requests, on_change=self.sync_totals)
        self.mission = WaypointProtocol(mav, now, stats, strict=strict, **kw)
        self.fence = FenceProtocol(mav, now, stats, **kw)
        self.rally = RallyProtocol(mav, now, stats, **kw)
        self.by_type = {p.mission_type: p for p in (self.mission, self.fence, self.rally)}

    # -- the mapping -----------------------------------------------------------
    def __getitem__(self, mtype: int) -> list[Item]:
        return self.by_type[mtype].items

    def __iter__(self):
        return iter(self.by_type)

    def __len__(self) -> int:
        return len(self.by_type)

    def items_for_download(self, mtype: int) -> list[Item]:
        """The items of one type as a download returns them (none for an unknown type)."""
        p = self.by_type.get(mtype)
        return p.items_for_download() if p is not None else []

    def sync_totals(self) -> None:
        """Every type's *_TOTAL parameter from its store."""
        for p in self.by_type.values():
            self.params[p.total_param][0] = float(len(p.items))

    # -- messages ----------------------------------------------------------------
    def handle(self, link, m) -> bool:
        """Act on ``m`` if it is a mission-protocol message (True) for the type it names."""
        name = m.get_type()
        if name == "MISSION_ACK":
            return True   # the end of a download: nothing to release (downloads are stateless)
        if name == "MISSION_ITEM":
            # a peer that sends float items may not know MISSION_REQUEST_INT: its uploads get
            # plain MISSION_REQUEST from now on
            link.prefers_int = False
        if name not in _HANDLERS and name != "MISSION_CLEAR_ALL":
            return False
        if not targets_us(m):
            return True
        mtype = getattr(m, "mission_type", M.MAV_MISSION_TYPE_MISSION)
        if name == "MISSION_CLEAR_ALL":
            self._clear(link, m, mtype)
            return True
        p = self.by_type.get(mtype)
        if p is not None:
            _HANDLERS[name](p, link, m)
        elif name in UNKNOWN_TYPE_REPLY:
            self._ack(link, m, UNKNOWN_TYPE_REPLY[name], mtype)
        return True

    def _ack(self, link, m, result: int, mtype: int) -> None:
        link.send(self.mav.mission_ack_encode(m.get_srcSystem(), m.get_srcComponent(), result, mtype))

    def _clear(self, link, m, mtype: int) -> None:
        if mtype == M.MAV_MISSION_TYPE_ALL:
            cleared = list(self.by_type.values())
        elif mtype in self.by_type:
            cleared = [self.by_type[mtype]]
        else:
            self._ack(link, m, UNKNOWN_TYPE_REPLY["MISSION_CLEAR_ALL"], mtype)
            return
        for p in cleared:
            p.items = []
        link.uploads.pop(mtype, None)
        for p in cleared:
            p.cleared()
        self.sync_totals()
        self._ack(link, m, M.MAV_MISSION_ACCEPTED, mtype)

    def poll(self, link) -> None:
        """Repeat due final ACKs on ``link``, re-request overdue items, give stalled uploads up."""
        now = self.now()
        if link.pending_acks:
            due = [p for p in link.pending_acks if p[0] <= now]
            link.pending_acks = [p for p in link.pending_acks if p[0] > now]
            for _, peer, mtype in due:
                link.send(self.mav.mission_ack_encode(peer[0], peer[1], M.MAV_MISSION_ACCEPTED, mtype))
        for mtype, up in list(link.uploads.items()):
            self.by_type[mtype].poll_upload(link, up, now)
