"""The drive interface (docs/design.md, "Drive interface"): CiA 402 drive emulators on a CAN bus.

Modules, one job each:

- ``busload``: wire time of a bus cycle (classic CAN with worst-case stuffing, CAN FD); refuses
  a cycle its frames do not fit, warns above 70 %.
- ``bus``: the ``Link``, the wire (simulated in-process by default, python-can buses at the edges),
  with wire time, error counters and bus-off, that dispatches frames
  synchronously between the master and the drive station, with fault injection and recording.
- ``cia402``: the drive side of the CiA 402 state machine.
- ``drive/``: the emulated drives, one job a module: ``node`` (the CiA 301 node,
  ``canopen.LocalNode`` from ``drive402.eds``: SDO checked against the EDS with the standard's
  aborts, NMT resets), ``dictionary`` (SDO hooks, PDOs, heartbeat consumer), ``interpolation``
  (CSP, CSV, CST between SYNCs), ``reactions`` (faults, EMCY, ramps, the holding brake),
  ``profiles`` (profile position, profile velocity and homing), ``emulator`` (``DriveEmulator``:
  state machine, modes, the 400 us loop), ``station`` (``DriveStation``: six drives behind the
  frame check), ``server`` (the six drives and the plant served to a master of the user's own on
  any python-can bus, ``waiter hil drives``, paced to 400 us, in bounded memory) and ``cli`` (the
  options and command of ``waiter hil drives``).
- ``master``: canopen's ``Network`` + ``BaseNode402`` + ``SyncProducer``: SDO configuration,
  state machine, cyclic setpoints and feedback, the watch of every drive (quick stop of all).
- ``runner``: lock-step (and wall-clock paced) cycles of bus, drives and plant; ``MasterRig``:
  the master alone on a real bus, paced, its frames received in a thread.
- ``loop``: what the three run loops (``HilRig``, ``MasterRig``, ``drive.server.DriveServer``)
  share: one ``Pacer``, one ``Trace`` (bounded when asked), the timing ``Series``; the CAN log's
  path is ``bus.can_log_path``.
- ``replay``: a plan or a CAN log through the drives, with the trace, hil.json and the log;
  ``replay_plan_master_only`` for ``hil replay --no-emulators``.
- ``bridge``: a python-can-remote bridge in its own process on a free port (``RemoteBridge``) or
  in this one (``start_bridge``), and the real-time priorities of a bench's processes.
- ``plots``: a replay's figures: tracking error through CAN (against a direct run) and the
  drives' CiA 402 states over time.
- ``faults``: dropped, delayed, duplicated, corrupted frames; drive faults; master bus-off.
- ``safety``: setpoint limits before anything is sent.
- ``backend``: the WaiterEnv backend "hil".
- ``cli``: ``waiter hil replay [--no-emulators] | replay-log | busload | drives``.
"""
