"""The drive's CANopen node (CiA 301): canopen's ``LocalNode`` and ``SdoServer`` with the checks
the standard asks of a device's SDO server and NMT slave (``emulator`` builds the CiA 402 drive
on it).

- ``DriveNode``: every SDO download validated against the EDS (sub-index, LowLimit/HighLimit,
  the PDO rules) and refused with the standard's abort code; no SDO in STOPPED; NMT reset node /
  reset communication restore the power-on values, send the boot-up message and enter
  PRE-OPERATIONAL.
- ``DriveSdoServer``: canopen's server with its transfer state kept (a stray segment is aborted).
"""
from __future__ import annotations

import math

import canopen
from canopen import objectdictionary
from canopen.pdo.base import PDO_NOT_VALID
from canopen.sdo import SdoAbortedError, SdoServer
from canopen.sdo import constants as sdo_constants

NMT_COB_ID = 0x000
# SDO abort codes (CiA 301 7.2.4.3.17, the table of abort codes)
ABORT_UNSUPPORTED_ACCESS = 0x06010000   # e.g. a PDO mapping written while the PDO is valid
ABORT_READ_ONLY = 0x06010002
ABORT_NOT_IN_OD = 0x06020000            # also: a mapped object that does not exist
ABORT_NOT_MAPPABLE = 0x06040041         # object cannot be mapped to the PDO (or not in this direction)
ABORT_PDO_LENGTH = 0x06040042           # number and length of the mapped objects exceed the PDO
ABORT_INCOMPATIBLE = 0x06040043         # general parameter incompatibility
ABORT_LENGTH = 0x06070010
ABORT_NO_SUBINDEX = 0x06090011
ABORT_VALUE_RANGE = 0x06090030
ABORT_VALUE_HIGH = 0x06090031
ABORT_VALUE_LOW = 0x06090032
ABORT_MAX_BELOW_MIN = 0x06090036

# NMT (CiA 301 7.2.8.3.1): the command specifiers a slave obeys, and the states SDO is served in
NMT_START, NMT_STOP, NMT_PRE_OPERATIONAL, NMT_RESET_NODE, NMT_RESET_COMMUNICATION = 0x01, 0x02, 0x80, 0x81, 0x82
NMT_COMMANDS = (NMT_START, NMT_STOP, NMT_PRE_OPERATIONAL, NMT_RESET_NODE, NMT_RESET_COMMUNICATION)
SDO_STATES = ("PRE-OPERATIONAL", "OPERATIONAL")

# PDO transmission types the drive implements (CiA 301, objects 1400h / 1800h sub-index 2):
# RPDO 0-240 synchronous, 254/255 event-driven; TPDO 1-240 every n-th SYNC, 254/255 on event
RPDO_TRANSMISSION_TYPES = frozenset(range(0, 241)) | {254, 255}
TPDO_TRANSMISSION_TYPES = frozenset(range(1, 241)) | {254, 255}
MAX_MAPPED_OBJECTS, MAX_PDO_BITS = 8, 64
RTR_NOT_ALLOWED, FRAME_29_BIT = 1 << 30, 1 << 29


def restricted_can_id(can_id: int) -> bool:
    """CAN-IDs no PDO may use (CiA 301 7.3.5, restricted CAN-IDs): NMT, SYNC/EMCY/TIME reserved,
    the default SDO and NMT error-control ranges."""
    return (can_id <= 0x7F or 0x101 <= can_id <= 0x180 or 0x581 <= can_id <= 0x5FF or 0x601 <= can_id <= 0x67F
            or 0x6E0 <= can_id <= 0x6FF or can_id >= 0x701)


class DriveSdoServer(SdoServer):
    """canopen's SDO server with its transfer state kept: a segment that belongs to no transfer in
    progress (or to one of the other direction) is answered with abort 0x05040001 (CiA 301
    7.2.4.3: command specifier not valid), where canopen's server would fail on its empty buffer."""

    def __init__(self, rx_cobid, tx_cobid, node):
        super().__init__(rx_cobid, tx_cobid, node)
        self._transfer: str | None = None

    def on_request(self, can_id, data, timestamp) -> None:
        ccs = data[0] & 0xE0
        if ccs in (sdo_constants.REQUEST_SEGMENT_UPLOAD, sdo_constants.REQUEST_SEGMENT_DOWNLOAD):
            wanted = "upload" if ccs == sdo_constants.REQUEST_SEGMENT_UPLOAD else "download"
            if self._transfer != wanted:
                self.abort(sdo_constants.ABORT_INVALID_COMMAND_SPECIFIER)
                return
        else:
            self._transfer = None
        super().on_request(can_id, data, timestamp)

    def init_upload(self, request) -> None:
        self._buffer = None
        super().init_upload(request)
        self._transfer = "upload" if self._buffer else None

    def segmented_upload(self, command) -> None:
        super().segmented_upload(command)
        if not self._buffer:
            self._transfer = None

    def init_download(self, request) -> None:
        self._buffer = None
        super().init_download(request)
        self._transfer = "download" if self._buffer is not None else None

    def segmented_download(self, command, request) -> None:
        super().segmented_download(command, request)
        if command & sdo_constants.NO_MORE_DATA:
            self._transfer = None

    def abort(self, abort_code=sdo_constants.ABORT_GENERAL_ERROR) -> None:
        self._transfer, self._buffer = None, None
        self._index, self._subindex = self._index or 0, self._subindex or 0
        super().abort(abort_code)


class DriveNode(canopen.LocalNode):
    """canopen's ``LocalNode`` with the checks CiA 301 asks of a device's SDO server and NMT slave.

    - Every download is validated before it is stored: the sub-index exists (a VAR has only
      sub-index 0), the value lies within the EDS's LowLimit/HighLimit and is finite, the PDO
      parameter rules hold; then the ``validators`` (the application's own checks) run. A refusal
      is an ``SdoAbortedError`` with the standard's code, answered as an SDO abort.
    - SDO requests are served in PRE-OPERATIONAL and OPERATIONAL only (``DriveSdoServer``).
    - NMT reset node / reset communication restore the power-on values (the dictionary as it was
      at ``boot``: the EDS defaults plus what was commissioned before), send the boot-up message
      and enter PRE-OPERATIONAL; ``on_nmt(command, state_before)`` then tells the application.

    Attributes:
        validators: callables (index, subindex, od, value) raising SdoAbortedError.
        on_stored: callables (index, subindex, value) after a value was stored.
        on_nmt: callable (command, state_before) after an NMT command addressed to the node.
        rejected: callable (can_id, data, exc) for a frame one of its callbacks failed on.
    """

    def __init__(self, node_id: int, object_dictionary, on_nmt=None):
        super().__init__(node_id, object_dictionary)
        self.sdo = DriveSdoServer(0x600 + self.id, 0x580 + self.id, self)
        self.validators: list = []
        self.on_stored: list = []
        self.on_nmt = on_nmt
        self.rejected = None
        self._power_on: dict[int, dict[int, bytes]] = {}

    # --- network ----------------------------------------------------------------------------
    def associate_network(self, network) -> None:
        super().associate_network(network)
        network.unsubscribe(self.sdo.rx_cobid, self.sdo.on_request)
        network.unsubscribe(NMT_COB_ID, self.nmt.on_command)
        network.subscribe(self.sdo.rx_cobid, self._on_sdo_request)
        network.subscribe(NMT_COB_ID, self._on_nmt_command)

    def remove_network(self) -> None:
        if self.has_network():
            net = self.network
            net.unsubscribe(self.sdo.rx_cobid, self._on_sdo_request)
            net.unsubscribe(NMT_COB_ID, self._on_nmt_command)
            net.subscribe(self.sdo.rx_cobid, self.sdo.on_request)
            net.subscribe(NMT_COB_ID, self.nmt.on_command)
        super().remove_network()

    def boot(self) -> None:
        """Power-up: keep the power-on values, boot-up message, then PRE-OPERATIONAL."""
        self._power_on = {i: dict(subs) for i, subs in self.data_store.items()}
        self.nmt.send_command(NMT_RESET_NODE)
        self.nmt.send_command(NMT_PRE_OPERATIONAL)

    def _on_sdo_request(self, can_id, data, timestamp) -> None:
        # CiA 301 7.3.2.2.2 (NMT states): no SDO in INITIALISATION and STOPPED; an SDO frame is 8 bytes
        if self.nmt.state in SDO_STATES and len(data) == 8:
            self.sdo.on_request(can_id, data, timestamp)

    def _on_nmt_command(self, can_id, data, timestamp) -> None:
        if len(data) != 2:
            return
        command, node_id = data[0], data[1]
        if node_id not in (0, self.id) or command not in NMT_COMMANDS:
            return
        before = self.nmt.state
        if command in (NMT_RESET_NODE, NMT_RESET_COMMUNICATION):
            # reset application restores 2000h-9FFFh, then both reset 1000h-1FFFh (CiA 301 7.3.2.2.1)
            application = command == NMT_RESET_NODE
            for index in list(self.data_store):
                if application or 0x1000 <= index <= 0x1FFF:
                    del self.data_store[index]
            for index, subs in self._power_on.items():
                if application or 0x1000 <= index <= 0x1FFF:
                    self.data_store[index] = dict(subs)
            self.nmt.send_command(NMT_RESET_NODE)  # INITIALISATION: the boot-up message
            self.nmt.send_command(NMT_PRE_OPERATIONAL)  # automatic; heartbeat from the restored 0x1017
        else:
            self.nmt.on_command(can_id, data, timestamp)
        if self.on_nmt is not None:
            self.on_nmt(command, before)

    # --- the object dictionary --------------------------------------------------------------
    def entry(self, index: int, subindex: int):
        """The dictionary entry of index:subindex, or the SDO abort for a missing one."""
        if index not in self.object_dictionary:
            raise SdoAbortedError(ABORT_NOT_IN_OD)
        obj = self.object_dictionary[index]
        if isinstance(obj, objectdictionary.ODVariable):
            if subindex != 0:  # LocalNode would take any sub-index of a VAR as the VAR itself
                raise SdoAbortedError(ABORT_NO_SUBINDEX)
            return obj
        if subindex not in obj.subindices:
            raise SdoAbortedError(ABORT_NO_SUBINDEX)
        return obj[subindex]

    def value(self, index: int, subindex: int = 0):
        """The stored value of index:subindex (decoded)."""
        return self.entry(index, subindex).decode_raw(self.get_data(index, subindex))

    def get_data(self, index: int, subindex: int, check_readable: bool = False) -> bytes:
        self.entry(index, subindex)
        return super().get_data(index, subindex, check_readable)

    def set_data(self, index: int, subindex: int, data: bytes, check_writable: bool = False) -> None:
        obj = self.entry(index, subindex)
        if check_writable and not obj.writable:
            raise SdoAbortedError(ABORT_READ_ONLY)
        if obj.data_type in objectdictionary.NUMBER_TYPES:
            if 8 * len(data) != len(obj):
                raise SdoAbortedError(ABORT_LENGTH)
            value = obj.decode_raw(data)
            self._check_range(obj, value)
        else:
            value = bytes(data)
        if 0x1400 <= index <= 0x1BFF:
            self._check_pdo_parameter(index, subindex, value)
        elif index == 0x1016:
            self._check_heartbeat_consumer(subindex, value)
        for validate in self.validators:
            validate(index, subindex, obj, value)
        super().set_data(index, subindex, data, check_writable)
        for hook in self.on_stored:
            hook(index, subindex, value)

    @staticmethod
    def _check_range(obj, value) -> None:
        if isinstance(value, float) and not math.isfinite(value):
            raise SdoAbortedError(ABORT_VALUE_RANGE)
        if obj.min is not None and value < obj.min:
            raise SdoAbortedError(ABORT_VALUE_LOW)
        if obj.max is not None and value > obj.max:
            raise SdoAbortedError(ABORT_VALUE_HIGH)

    def _check_heartbeat_consumer(self, subindex: int, value: int) -> None:
        """CiA 301, object 1016h: node id in bits 16-23, time (ms) in bits 0-15, bits 24-31 reserved;
        two entries for one node id (both with a time) are refused with 0x06040043."""
        node_id, time_ms = (value >> 16) & 0xFF, value & 0xFFFF
        if value >> 24 or node_id > 127:
            raise SdoAbortedError(ABORT_VALUE_RANGE)
        if not (node_id and time_ms):
            return
        for sub in self.object_dictionary[0x1016].subindices:
            if sub not in (0, subindex):
                other = self.value(0x1016, sub)
                if (other >> 16) & 0xFF == node_id and other & 0xFFFF:
                    raise SdoAbortedError(ABORT_INCOMPATIBLE)

    def _check_pdo_parameter(self, index: int, subindex: int, value: int) -> None:
        """The PDO rules of CiA 301 (objects 1400h-15FFh / 1800h-19FFh communication, 1600h-17FFh /
        1A00h-1BFFh mapping): a mapping is changed only while the PDO is invalid (COB-ID bit 31)
        and its sub-index 0 is 0; sub-index 0 validates the whole mapping; a valid PDO keeps its
        CAN-ID, inhibit time and SYNC start value."""
        receive = index < 0x1800
        is_comm = (index & 0x0200) == 0
        comm = index if is_comm else index - 0x200
        if comm not in self.object_dictionary:
            raise SdoAbortedError(ABORT_NOT_IN_OD)
        cob_id = self.value(comm, 1)
        valid = not cob_id & PDO_NOT_VALID
        if is_comm:
            if subindex == 1:
                can_id = value & 0x1FFFFFFF
                if value & FRAME_29_BIT or can_id > 0x7FF:  # 29-bit CAN-IDs are not supported
                    raise SdoAbortedError(ABORT_VALUE_RANGE)
                if not value & PDO_NOT_VALID:
                    if valid and (value ^ cob_id) & 0x3FFFFFFF & ~RTR_NOT_ALLOWED:
                        raise SdoAbortedError(ABORT_VALUE_RANGE)  # bits 0-29 fixed while the PDO exists
                    if restricted_can_id(can_id) or can_id == self.value(0x1005) & 0x7FF:
                        raise SdoAbortedError(ABORT_VALUE_RANGE)
            elif subindex == 2:
                if value not in (RPDO_TRANSMISSION_TYPES if receive else TPDO_TRANSMISSION_TYPES):
                    raise SdoAbortedError(ABORT_VALUE_RANGE)
            elif subindex in (3, 6) and valid and value != self.value(index, subindex):
                raise SdoAbortedError(ABORT_VALUE_RANGE)  # inhibit time, SYNC start value
            return
        if valid:
            raise SdoAbortedError(ABORT_UNSUPPORTED_ACCESS)  # step 1: destroy the PDO first
        if subindex == 0:
            if value > MAX_MAPPED_OBJECTS or value > len(self.object_dictionary[index]) - 1:
                raise SdoAbortedError(ABORT_PDO_LENGTH)
            bits = sum(self._mapped_bits(self.value(index, k), receive) for k in range(1, value + 1))
            if bits > MAX_PDO_BITS:
                raise SdoAbortedError(ABORT_PDO_LENGTH)
        else:
            if self.value(index, 0) != 0:
                raise SdoAbortedError(ABORT_UNSUPPORTED_ACCESS)  # step 2: sub-index 0 = 0 first
            if value:
                self._mapped_bits(value, receive)

    def _mapped_bits(self, entry: int, receive: bool) -> int:
        """The length of one mapping entry (index << 16 | sub-index << 8 | bits), or its abort."""
        index, subindex, bits = entry >> 16, (entry >> 8) & 0xFF, entry & 0xFF
        if index not in self.object_dictionary:
            raise SdoAbortedError(ABORT_NOT_IN_OD)
        obj = self.object_dictionary[index]
        if not isinstance(obj, objectdictionary.ODVariable):
            if subindex not in obj.subindices:
                raise SdoAbortedError(ABORT_NOT_IN_OD)
            obj = obj[subindex]
        elif subindex:
            raise SdoAbortedError(ABORT_NOT_IN_OD)
        if not obj.pdo_mappable or not (obj.writable if receive else obj.readable):
            raise SdoAbortedError(ABORT_NOT_MAPPABLE)
        if bits != len(obj):  # whole objects only (the drive's codec is byte-aligned)
            raise SdoAbortedError(ABORT_INCOMPATIBLE)
        return bits
