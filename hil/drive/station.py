"""The drive station: the drives' side of the bus, one network and six ``DriveEmulator``.

Frames of the wrong length or with an unknown COB-ID are counted (0x2030, 0x2031) and ignored by
``DriveStation``; nothing a frame carries can raise out of a drive. ``IsolatingNotify`` runs every
subscriber of a frame even when one raises, so one drive's bad state never silences the others.
"""
from __future__ import annotations

import logging

import can
import numpy as np
from canopen.pdo.base import PdoMap

from ..bus import SyncNetwork
from .dictionary import SYNC_COB_ID
from .emulator import DriveEmulator, DriveEvent
from .node import NMT_COB_ID

logger = logging.getLogger(__name__)


class IsolatingNotify:
    """A ``canopen.Network`` mix-in whose ``notify`` runs every subscriber of a frame even when one
    raises (canopen's own loop ends at the first exception, so one node's failure would silence
    the nodes subscribed after it). A failure is handed to the node's ``rejected`` hook."""

    def notify(self, can_id: int, data, timestamp: float) -> None:
        for callback in tuple(self.subscribers.get(can_id, ())):
            try:
                callback(can_id, data, timestamp)
            except Exception as exc:  # noqa: BLE001 - any subscriber's failure is that node's alone
                node = owner_of(callback)
                hook = getattr(node, "rejected", None)
                if hook is not None:
                    hook(can_id, bytes(data), exc)
                else:
                    logger.warning("frame 0x%03X: %s failed: %s", can_id, callback, exc)
        self.scanner.on_message_received(can_id)


def owner_of(callback):
    """The node a network subscriber belongs to (a PDO map's node, or the bound method's object)."""
    obj = getattr(callback, "__self__", None)
    if isinstance(obj, PdoMap):
        return obj.pdo_node.node
    return getattr(obj, "node", obj) if isinstance(obj, DriveEmulator) else obj


class StationNetwork(IsolatingNotify, SyncNetwork):
    """The drive station's network: a ``SyncNetwork`` whose frames reach every drive subscribed,
    whatever another drive's callback does."""


class DriveStation:
    """The drives' side of the bus: one network, six drives, and the frame check in front of them.

    A received frame whose COB-ID no drive listens to is counted (0x2031) on every drive; one
    of the wrong length for its service (SYNC 0/1, NMT 2, SDO 8 bytes, heartbeat 1) is counted
    (0x2030) on the drives it addresses; both are ignored. An RPDO's length is checked by each
    drive that receives it, against its own mapping.
    """

    def __init__(self, link, node_ids, dt_s: float, q0_rad, clock, ods=None):
        self.network = StationNetwork(link, "drives")
        self.network.bus = link.attach("drives", self.on_frame)
        ods = ods or {}
        self.drives = [DriveEmulator(n, self.network, dt_s, float(q), clock, ods.get(n))
                       for n, q in zip(node_ids, q0_rad)]
        self.by_id = {d.id: d for d in self.drives}
        self._routes: dict = {}

    def boot(self) -> None:
        for d in self.drives:
            d.boot()

    def _owners(self, can_id: int):
        """(drives addressed, allowed lengths or None) for a COB-ID, or None if no drive listens."""
        if can_id == SYNC_COB_ID:
            return self.drives, (0, 1)
        if can_id == NMT_COB_ID:
            return self.drives, (2,)
        node = can_id - 0x600
        if node in self.by_id:
            return [self.by_id[node]], (8,)
        drives = [d for d in self.drives if can_id in d.rpdo_lengths]
        if drives:
            return drives, None
        drives = [d for d in self.drives if can_id in d.heartbeat_ids]
        return (drives, (1,)) if drives else None

    def on_frame(self, msg: can.Message) -> None:
        cid = msg.arbitration_id
        owners = self._routes.get(cid, False)
        if owners is False:
            owners = self._routes[cid] = self._owners(cid)
        self._deliver(msg, owners)
        if cid == NMT_COB_ID or 0x600 < cid < 0x680:  # NMT and SDO writes change what the drives hear
            self._routes = {}

    def _deliver(self, msg: can.Message, owners) -> None:
        if owners is None or msg.is_remote_frame:
            for d in self.drives:
                d.counters.unknown_cob_id += 1
            return
        drives, lengths = owners
        if lengths is not None and len(msg.data) not in lengths:
            for d in drives:
                d.counters.malformed += 1
            return
        self.network.notify(msg.arbitration_id, msg.data, msg.timestamp)

    def step(self, q, qd) -> np.ndarray:
        """One 400 us loop of every drive: torques (n,) N m."""
        return np.array([d.step(a, b) for d, a, b in zip(self.drives, q.tolist(), qd.tolist())])

    def events(self) -> list[DriveEvent]:
        return sorted((e for d in self.drives for e in d.events), key=lambda e: (e.t_s, e.node_id))
