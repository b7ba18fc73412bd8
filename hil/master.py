"""The master on the controller side: canopen's own client stack drives the emulated drives.

``canopen.Network`` (a ``SyncNetwork``: frames dispatched by the ``Link``), one
``canopen.profiles.p402.BaseNode402`` per axis for NMT, SDO configuration and the CiA 402
state machine, the network's ``SyncProducer`` for SYNC, cyclic RPDOs with the plan's setpoints
and TPDO feedback. The PDO layout (written by SDO, ``configure``):

=======  ============  =====  ===============================================  ======
PDO      COB-ID        type   objects                                          bytes
=======  ============  =====  ===============================================  ======
RPDO1    0x200 + id    255    controlword 0x6040 (event: used by BaseNode402)  2
RPDO2    0x300 + id    1      target position 0x607A, velocity offset 0x60B1   8
RPDO3    0x400 + id    1      torque offset 0x60B2                             2
TPDO1    0x180 + id    255    statusword 0x6041 (sent when it changes)         2
TPDO2    0x280 + id    1      position actual 0x6064                           4
=======  ============  =====  ===============================================  ======

Per 2 ms cycle that is SYNC plus 18 frames; ``cyclic_frame_bytes`` feeds the bus-load model.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
from canopen.profiles.p402 import BaseNode402

from waiter_env.control import CascadedPDGains
from waiter_env.errors import WaiterError

from . import cia402
from .drive import pdo_codec
from .units import (ACCEL_UNIT_RAD_S2, EDS_PATH, POSITION_UNIT_RAD, RATED_TORQUE_FRACTION, VELOCITY_UNIT_RAD_S,
                    to_increments, INT16_MIN, INT16_MAX)

RPDO_LAYOUT = {1: ((0x6040,), 255), 2: ((0x607A, 0x60B1), 1), 3: ((0x60B2,), 1)}
TPDO_LAYOUT = {1: ((0x6041,), 255), 2: ((0x6064,), 1)}
OBJECT_BYTES = {0x6040: 2, 0x6041: 2, 0x607A: 4, 0x60B1: 4, 0x60B2: 2, 0x6064: 4}
QUICK_STOP_CW = 0x02


class MasterError(WaiterError, RuntimeError):
    """The master could not configure or enable a drive."""


def cyclic_frame_bytes(n_axes: int) -> list[int]:
    """Data lengths of the frames of one bus cycle: SYNC and each axis's synchronous PDOs."""
    per_axis = [sum(OBJECT_BYTES[o] for o in objs) for layout in (RPDO_LAYOUT, TPDO_LAYOUT)
                for objs, tt in layout.values() if tt <= 240]
    return [0] + per_axis * n_axes


@dataclass(frozen=True)
class DriveSettings:
    """What the master writes to every drive by SDO before enabling it (SI units; per axis arrays
    come from the scenario and the gains).

    Attributes:
        following_error_window_rad / following_error_timeout_ms: 0x6065 / 0x6066.
        quick_stop_option: 0x605A (2: ramp at 0x6085, then SWITCH ON DISABLED).
        fault_reaction: 0x605E (2: quick-stop ramp, then FAULT).
        quick_stop_decel_rad_s2 / profile_decel_rad_s2: 0x6085 / 0x6084.
        loss_limit_cycles / loss_reaction: 0x2020 / 0x2021 (0 quick stop, 1 fault).
        heartbeat_ms: 0x1017 (0: off).
    """

    following_error_window_rad: float = 0.05
    following_error_timeout_ms: int = 10
    quick_stop_option: int = 2
    fault_reaction: int = 2
    quick_stop_decel_rad_s2: float = 20.0
    profile_decel_rad_s2: float = 5.0
    loss_limit_cycles: int = 3
    loss_reaction: int = 0
    heartbeat_ms: int = 100
    mode: int = cia402.MODE_CSP


class Master:
    """The CANopen master of the six axes.

    Args:
        link: the bus link (``hil.bus.Link``).
        node_ids: the drives' node ids, in joint order.
        tau_max_nm, q_min_rad, q_max_rad: (n,) limits written to the drives (0x6076/0x6072, 0x607D).
        cycle_s: the bus cycle, s (0x1006, 0x60C2).
        ods: parsed EDS per node id (``units.object_dictionaries``); default: parse the EDS.
    """

    def __init__(self, link, node_ids, tau_max_nm, q_min_rad, q_max_rad, cycle_s: float, ods=None):
        # BaseNode402 warns that 0x6060/0x6061 are not in a PDO: the mode is set once, by SDO, on
        # purpose (its PDO path waits for a TPDO with a wall-clock timeout, which lock-step lacks)
        logging.getLogger("canopen.profiles.p402").setLevel(logging.ERROR)
        self.link = link
        self.network = link.network("master")
        ods = ods or {}
        self.nodes = [BaseNode402(n, ods.get(n, str(EDS_PATH))) for n in node_ids]
        for node in self.nodes:
            self.network.add_node(node)
        self.tau_max_nm = np.asarray(tau_max_nm, float)
        self.rated_nm = self.tau_max_nm * RATED_TORQUE_FRACTION
        self.q_min_rad, self.q_max_rad = np.asarray(q_min_rad, float), np.asarray(q_max_rad, float)
        self.cycle_s = float(cycle_s)
        n = len(self.nodes)
        self.position_actual_rad = np.full(n, np.nan)
        self.feedback_count = np.zeros(n, int)
        self.emcy: list[dict] = []
        self.events: list[dict] = []
        self.heartbeats = np.zeros(n, int)
        self.last_heartbeat_s = np.full(n, np.nan)
        self.heartbeat_period_s = 0.0
        self.sync_count = 0
        self.stopping = False
        self._setpoint_vars: list[tuple] = []
        self._feedback_codec: list[tuple] = []

    # --- configuration ------------------------------------------------------------------------
    def configure(self, gains: CascadedPDGains, settings: DriveSettings = DriveSettings()) -> None:
        """NMT pre-operational, limits, gains, modes and the PDO layout by SDO, then OPERATIONAL."""
        self.network.nmt.state = "PRE-OPERATIONAL"
        self.heartbeat_period_s = settings.heartbeat_ms * 1e-3
        self.last_heartbeat_s[:] = self.link.clock()
        for j, node in enumerate(self.nodes):
            self._write_parameters(j, node, gains, settings)
            self._write_pdo_layout(node)
            node.setup_402_state_machine(read_pdos=False)
            node.emcy.add_callback(lambda e, n=node.id: self._on_emcy(n, e))
            node.nmt.add_heartbeat_callback(lambda state, j=j: self._on_heartbeat(j))
            # the feedback TPDO is decoded here (a struct per cycle); BaseNode402 only needs TPDO1
            node.tpdo[2].callbacks = [lambda pdo, j=j: self._on_feedback(j, pdo)]
            rp2, rp3 = node.rpdo[2], node.rpdo[3]
            (_, pos, o_pos), (_, vel, o_vel) = pdo_codec(rp2)
            (_, tau, o_tau), = pdo_codec(rp3)
            self._setpoint_vars.append((rp2, rp3, pos.pack_into, o_pos, vel.pack_into, o_vel, tau.pack_into, o_tau))
            self._feedback_codec.append(pdo_codec(node.tpdo[2])[0])
        self.network.nmt.state = "OPERATIONAL"

    def _write_parameters(self, j: int, node: BaseNode402, gains: CascadedPDGains, s: DriveSettings) -> None:
        sdo = node.sdo
        sdo[0x1006].raw = int(round(self.cycle_s * 1e6))
        sdo[0x60C2][1].raw = int(round(self.cycle_s * 1e3))
        sdo[0x60C2][2].raw = -3
        sdo[0x6076].raw = int(round(self.rated_nm[j] * 1e3))
        sdo[0x6072].raw = int(round(1000.0 / RATED_TORQUE_FRACTION))
        sdo[0x607D][1].raw = to_increments(self.q_min_rad[j], POSITION_UNIT_RAD)
        sdo[0x607D][2].raw = to_increments(self.q_max_rad[j], POSITION_UNIT_RAD)
        sdo[0x6065].raw = to_increments(s.following_error_window_rad, POSITION_UNIT_RAD, 0)
        sdo[0x6066].raw = int(s.following_error_timeout_ms)
        sdo[0x605A].raw = s.quick_stop_option
        sdo[0x605E].raw = s.fault_reaction
        sdo[0x6085].raw = to_increments(s.quick_stop_decel_rad_s2, ACCEL_UNIT_RAD_S2, 0, 2**32 - 1)
        sdo[0x6084].raw = to_increments(s.profile_decel_rad_s2, ACCEL_UNIT_RAD_S2, 0, 2**32 - 1)
        sdo[0x2020].raw = s.loss_limit_cycles
        sdo[0x2021].raw = s.loss_reaction
        inertia = gains.inertia_kg_m2[j] if gains.inertia_kg_m2 is not None else 0.0
        limit = gains.integral_limit_nm[j]
        for index, value in ((0x2010, gains.kp_pos_1_s[j]), (0x2011, gains.kv_nm_s_rad[j]),
                             (0x2012, gains.ki_vel_nm_rad[j]), (0x2013, limit if np.isfinite(limit) else 0.0),
                             (0x2014, inertia)):
            sdo[index].raw = float(value)
        sdo[0x6060].raw = s.mode
        sdo[0x1017].raw = s.heartbeat_ms

    def _write_pdo_layout(self, node: BaseNode402) -> None:
        for maps, layout in ((node.rpdo, RPDO_LAYOUT), (node.tpdo, TPDO_LAYOUT)):
            for number, pdo in maps.map.items():
                pdo.read(from_od=True)  # COB-IDs from the EDS
                pdo.clear()
                pdo.enabled = number in layout
                if pdo.enabled:
                    objs, pdo.trans_type = layout[number]
                    for index in objs:
                        pdo.add_variable(index)
                pdo.save()

    # --- the state machine (canopen's BaseNode402) --------------------------------------------
    def enable(self, real_bus: bool = False) -> None:
        """Walk every drive to OPERATION ENABLED. On a bus other than virtual only with real_bus."""
        if not self.link.config.is_virtual and not real_bus:
            raise MasterError(f"refusing to enable drives on interface {self.link.config.interface!r} "
                              "without --real-bus")
        for node in self.nodes:
            self._walk(node, "OPERATION ENABLED")

    def disable(self) -> None:
        """Back to SWITCH ON DISABLED (the brakes hold the axes)."""
        for node in self.nodes:
            if node.state not in ("FAULT", "FAULT REACTION ACTIVE", "SWITCH ON DISABLED"):
                self._walk(node, "SWITCH ON DISABLED")

    def _walk(self, node: BaseNode402, target: str) -> None:
        try:
            node.state = target
        except (RuntimeError, ValueError) as exc:
            raise MasterError(f"drive {node.id}: cannot reach {target} from {node.state}: {exc}") from None

    def states(self) -> list[str]:
        return [node.state for node in self.nodes]

    # --- cyclic exchange ----------------------------------------------------------------------
    def send_setpoints(self, q_rad, qd_rad_s, tau_nm) -> None:
        """One RPDO2 (position, velocity offset) and RPDO3 (torque offset) per axis."""
        rated = self.rated_nm
        for j, (rp2, rp3, pos, o_pos, vel, o_vel, tau, o_tau) in enumerate(self._setpoint_vars):
            pos(rp2.data, o_pos, to_increments(q_rad[j], POSITION_UNIT_RAD))
            vel(rp2.data, o_vel, to_increments(qd_rad_s[j], VELOCITY_UNIT_RAD_S))
            tau(rp3.data, o_tau, to_increments(tau_nm[j], rated[j] * 1e-3, INT16_MIN, INT16_MAX))
            rp2.transmit()
            rp3.transmit()

    def sync(self) -> None:
        """SYNC (SyncProducer) and the master's reactions: a drive in FAULT, or one whose
        heartbeat (0x1017) has not come for 2.5 periods (canopen only records heartbeats, so the
        consumer's timeout is checked here), quick-stops all the others."""
        self.network.sync.transmit()
        self.sync_count += 1
        if self.stopping:
            return
        if any(n.is_faulted() for n in self.nodes):
            self.quick_stop_all("a drive reported FAULT")
        elif self.heartbeat_period_s > 0:
            silent = np.flatnonzero(self.link.clock() - self.last_heartbeat_s > 2.5 * self.heartbeat_period_s)
            if silent.size:
                self.quick_stop_all(f"heartbeat of drive {self.nodes[silent[0]].id} lost")

    def quick_stop_all(self, why: str) -> None:
        self.stopping = True
        self.events.append({"t_s": self.link.clock(), "what": f"master quick stop: {why}"})
        for node in self.nodes:
            if node.state == "OPERATION ENABLED":
                node.controlword = QUICK_STOP_CW

    def _on_feedback(self, j: int, pdo) -> None:
        _, st, offset = self._feedback_codec[j]
        self.position_actual_rad[j] = st.unpack_from(pdo.data, offset)[0] * POSITION_UNIT_RAD
        self.feedback_count[j] += 1

    def _on_emcy(self, node_id: int, entry) -> None:
        self.emcy.append({"t_s": self.link.clock(), "node_id": node_id, "code": f"0x{entry.code:04X}",
                          "register": entry.register, "description": entry.get_desc()})

    def _on_heartbeat(self, j: int) -> None:
        self.heartbeats[j] += 1
        self.last_heartbeat_s[j] = self.link.clock()
