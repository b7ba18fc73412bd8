"""The emulated CiA 402 drives (the drives' side of the bus), one job a module as canopen keeps
``node/local.py``, ``sdo/server.py`` and ``profiles/p402.py``:

- ``node``: the drive's CiA 301 node (``canopen.LocalNode`` from ``drive402.eds``): SDO checked
  against the EDS with the standard's aborts, NMT resets;
- ``dictionary``: what the drive makes of its object dictionary: SDO hooks and cached
  parameters, the PDO maps and their transmission, the heartbeat consumer;
- ``interpolation``: CSP, CSV and CST between the setpoints latched at SYNC, with the
  transport's jitter absorbed;
- ``reactions``: faults, EMCY, the quick stop and fault reaction ramps, the holding brake;
- ``profiles``: profile position, profile velocity and homing on the drive's loop;
- ``emulator``: ``DriveEmulator``, the state machine, the modes and the 400 us axis loop, on
  the three above;
- ``station``: ``DriveStation``, six drives on one network behind the frame check;
- ``server``: the station and the plant served to a master of the user's own on any python-can
  bus (``waiter hil drives``), paced to 400 us, in bounded memory;
- ``cli``: the options and command of ``waiter hil drives``.

The names below are imported on first use (PEP 562): ``hil.drive.cli``, which ``waiter --help``
loads, costs no canopen import.
"""
from __future__ import annotations

import importlib

_EXPORTS = {
    "DriveEmulator": "emulator", "DriveCounters": "emulator", "DriveEvent": "emulator", "AxisLoop": "emulator",
    "DriveStation": "station", "IsolatingNotify": "station", "StationNetwork": "station",
    "SYNC_COB_ID": "dictionary", "pdo_codec": "dictionary",
    "DriveNode": "node",
}
__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f".{module}", __name__), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_EXPORTS))
