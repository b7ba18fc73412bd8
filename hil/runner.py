"""The runner: plant, drive station, master and bus in one deterministic loop.

Lock-step (default): one bus cycle (4 ms = 10 plant steps by default) is

1. delayed frames whose time has come go on the wire (fault injection);
2. the master sends SYNC; the drives latch the setpoints received since the last SYNC and
   answer with their TPDOs (position actual); the master looks at every drive (``Master.sync``)
   and, on any drive's reaction, quick-stops every axis;
3. the master sends the setpoints of two cycles ahead (RPDO2, RPDO3 per axis), unless stopped;
4. once per plant step: every drive's 400 us loop computes its torque from the plant's joint,
   the plant steps once with the six torques, due heartbeats and bus-off restarts happen.

A run that the master stopped goes on to the plan's end and the settling time (the log and the
trace keep what came after the event), and ramps still running then are waited for (at most
``STOP_WAIT_S``) before the drives are disabled. Set-up and enabling run inside the same
try/finally as the cycles: a drive that fails to enable leaves no other drive enabled.

Every frame is dispatched synchronously by the ``Link``; time is the plant's (the CAN log's
timestamps are the link's absolute bus time). A run therefore repeats bit for bit. Paced mode runs
the same cycle against the wall clock and reports the cycle-to-cycle jitter (how much each
cycle's period differs from the nominal one: p50, p99, max), separately from the lateness
against the fixed schedule, and how many cycles overran their deadline.
"""
from __future__ import annotations

import functools
import math
import time
from dataclasses import dataclass, field

import numpy as np

from waiter_env.control import CascadedPDGains, default_gains
from waiter_env.errors import WaiterError
from waiter_env.plant.simulation import Plant, PlantConfig

from .bus import BusConfig, Link
from .busload import bus_load, check_bus_load
from .drive.station import DriveStation
from .faults import FaultConfig, FrameFaults
from .loop import Pacer, Trace
from .master import DriveSettings, Master, MasterError, cyclic_frame_bytes
from .units import object_dictionaries

NODE_IDS = (1, 2, 3, 4, 5, 6)
STOP_WAIT_S = 2.0
SDO_TIMEOUT_S = 1.0  # --no-emulators: how long an SDO answer may take


@functools.lru_cache(maxsize=1)
def shared_object_dictionaries() -> dict:
    """The EDS parsed once per process for the six node ids (``units.object_dictionaries``: the
    nodes keep their values, not the dictionaries, so rigs share them; parsing costs 30 ms each)."""
    return object_dictionaries(NODE_IDS)



def cycle_steps_and_load(config: HilConfig, dt_s: float) -> tuple[int, dict]:
    """Plant steps per bus cycle, and the bus load of six axes with their heartbeats (refused when
    the cycle is not a multiple of the plant step, names no known node, or does not fit the bus)."""
    cycle = config.bus.cycle_s
    steps = int(round(cycle / dt_s))
    if steps < 1 or abs(steps * dt_s - cycle) > 1e-9:
        raise RunnerError(f"bus cycle {cycle} s is not a multiple of the plant step {dt_s} s")
    config.faults.check(NODE_IDS)
    load = check_bus_load(bus_load(cyclic_frame_bytes(len(NODE_IDS)), cycle, config.bus.timing,
                                   heartbeats=len(NODE_IDS), heartbeat_period_s=config.settings.heartbeat_ms * 1e-3))
    return steps, load

class RunnerError(WaiterError, ValueError):
    """A run configuration that cannot work (cycle not a multiple of the plant step, ...)."""


@dataclass(frozen=True)
class HilConfig:
    """One HIL run.

    Attributes:
        bus: interface, channel, bit rates and bus cycle.
        settings: what the master writes to the drives.
        faults: fault injection (empty: none).
        paced: run against the wall clock instead of lock-step.
        real_bus: allow enabling drives on an interface other than virtual.
        settle_s: how long the runner keeps holding the last setpoint after the plan, s.
    """

    bus: BusConfig = field(default_factory=BusConfig)
    settings: DriveSettings = field(default_factory=DriveSettings)
    faults: FaultConfig = field(default_factory=FaultConfig)
    paced: bool = False
    real_bus: bool = False
    settle_s: float = 0.1


CUP_SAMPLE_CYCLES = 5  # the cups' slip is sampled every 5 bus cycles (10 ms): it costs a tenth of a cycle


class HilRig:
    """Plant, six drives, the master and the bus for one run (``close()`` when done).

    Args:
        scenario: the scenario (limits, plant).
        config: the HIL configuration.
        q0: (6,) start joints, rad (the plan's first sample).
        gains: the drives' cascaded PD gains (default: ``control.default_gains`` at q0).
        plant_config: plant options.
        with_master: build the master (False for replaying a CAN log straight to the drives).
        plant: an existing plant to drive (not closed by ``close``) instead of a new one.
        ods: parsed EDS per node id, shared between rigs (``units.object_dictionaries``).
    """

    def __init__(self, scenario, config: HilConfig, q0, gains: CascadedPDGains | None = None,
                 plant_config: PlantConfig = PlantConfig(), with_master: bool = True, plant: Plant | None = None,
                 ods: dict | None = None):
        self.scenario, self.config = scenario, config
        self._owns_plant = plant is None
        self.plant = Plant(scenario, plant_config, q0) if plant is None else plant
        self.dt_s = self.plant.dt_s
        cycle = config.bus.cycle_s
        self.steps_per_cycle, self.load = cycle_steps_and_load(config, self.dt_s)
        # fault windows are run-relative, like the drive and bus-off faults: plant time in both modes
        self.faults = FrameFaults(config.faults, self.plant_time_s, cycle) if config.faults.frames else None
        self.link = Link(config.bus, self.plant_time_s, self.faults, wall_clock=config.paced)
        model = scenario.robot_model(friction=False)
        ods = ods if ods is not None else shared_object_dictionaries()
        self.station = DriveStation(self.link, NODE_IDS, self.dt_s, self.plant.q, self.now_s, ods)
        self.master = None
        if with_master:
            self.master = Master(self.link, NODE_IDS, scenario.limits.tau_max_nm, model.q_min_rad, model.q_max_rad,
                                 cycle, ods)
        self.gains = gains if gains is not None else default_gains(model, self.plant.q0, self.dt_s)
        # the whole run (``loop.Trace``): per step, per cycle (statusword, position actual), the cups
        self.trace = Trace(len(NODE_IDS), self.plant.cups.count, dt_s=self.dt_s)
        self.cycles = 0
        self._cycle_t_s = 0.0
        self.jitter_s: list[float] = []
        self.cycle_starts_s: list[float] = []
        self.overruns = 0
        self._bus_off_armed = False
        self.setup_wall_s = 0.0
        self._drive_faults = list(config.faults.drive_faults)

    # --- time ---------------------------------------------------------------------------------
    def now_s(self) -> float:
        """The run's clock (events, faults, the master's watch): plant time in both modes."""
        return self.plant_time_s()

    def plant_time_s(self) -> float:
        """Simulated time since the rig's start, s."""
        return self.plant.steps * self.dt_s

    # --- phases -------------------------------------------------------------------------------
    def power_up(self) -> None:
        self.station.boot()

    def start(self, first, second) -> None:
        """Configure and enable: ``first`` (q, qd, tau) is pre-loaded before enabling (the torque
        offset the brake hands over to), ``second`` is the knot at the end of the first cycle."""
        self.power_up()
        self.master.configure(self.gains, self.config.settings)
        self.master.send_setpoints(*first)
        self.master.enable(real_bus=self.config.real_bus)
        self.master.send_setpoints(*second)
        self.link.start_run()

    def cycle(self, setpoint) -> None:
        """One bus cycle: SYNC, feedback, the next setpoint (q, qd, tau), then the drives' loops."""
        self.begin_cycle(setpoint)
        self.inner_steps(self.steps_per_cycle)
        self.end_cycle()

    def begin_cycle(self, setpoint) -> None:
        """The bus's part of a cycle: due faults, delayed frames, SYNC and the setpoint (or None)."""
        self._inject_due()
        self.link.release_delayed()
        master = self.master
        if master is not None:
            master.sync()
            if setpoint is not None and not master.stopping and "master" not in self.link.bus_off:
                master.send_setpoints(*setpoint)
        self.mark_cycle()

    def mark_cycle(self) -> None:
        """A bus cycle begins now (its time in the trace)."""
        self.cycles += 1
        self._cycle_t_s = self.plant.steps * self.dt_s

    def end_cycle(self, position_actual=None) -> None:
        """Record the cycle's drive states and position actual (the master's, or as given; NaN
        without either) and, every few cycles, the cups, once its steps ran."""
        plant = self.plant
        if position_actual is None:
            position_actual = self.master.position_actual_rad if self.master is not None else np.nan
        self.trace.cycle(self._cycle_t_s, [d.sm.statusword for d in self.station.drives], position_actual)
        if plant.cups.count and self.cycles % CUP_SAMPLE_CYCLES == 1:
            self.trace.cup(plant.steps * self.dt_s, plant.cup_slip_m(), plant.cup_sink_m())

    def inner_steps(self, n: int) -> None:
        plant, station, tr, dt = self.plant, self.station, self.trace, self.dt_s
        q, qd = plant.q, plant.qd  # copies: read once a step, for the drives and the trace
        for _ in range(n):
            plant.step(station.step(q, qd))
            self.link.tick()
            q, qd = plant.q, plant.qd
            tr.step(plant.steps * dt, q, qd, plant.tau_applied_nm)

    def _inject_due(self) -> None:
        now = self.plant_time_s()
        for node, at in list(self._drive_faults):
            if now >= at - 1e-9:
                self.station.by_id[node].inject_fault()
                self._drive_faults.remove((node, at))
        off = self.config.faults.bus_off_s
        if off is not None and not self._bus_off_armed and now >= off - 1e-9:
            self._bus_off_armed = True
            self.link.tx_fault("master", self.config.faults.bus_off_end_s)

    @property
    def bus_off_at_s(self) -> float | None:
        """When the master's controller first went bus-off (run time), or None."""
        return next((e["t_s"] for e in self.link.events if e["side"] == "master" and e["what"].find("-> BUS OFF") >= 0),
                    None)

    def finish(self) -> None:
        """Back to SWITCH ON DISABLED if the master can still talk to the drives: ramps still
        running (a quick stop, a fault reaction) are run to their end first, at most STOP_WAIT_S."""
        master = self.master
        if master is None:
            return
        busy = ("QUICK STOP ACTIVE", "FAULT REACTION ACTIVE")
        n = int(np.ceil(STOP_WAIT_S / self.config.bus.cycle_s))
        while n > 0 and "master" not in self.link.bus_off and any(s in busy for s in master.states()):
            self.cycle(None)
            n -= 1
        if "master" not in self.link.bus_off:
            master.disable()

    # --- the plan -----------------------------------------------------------------------------
    def run_plan(self, plan, progress=None) -> None:
        """Stream ``plan`` (a Trajectory on the plant grid) over the bus, then hold for settle_s."""
        n = self.steps_per_cycle
        m = len(plan.t)
        settle = int(np.ceil(self.config.settle_s / (n * self.dt_s)))
        cycles = int(np.ceil((m - 1) / n)) + settle

        def sample(k):
            k = min(k, m - 1)
            return plan.q[k], plan.qd[k], plan.tau_ff[k]

        t0 = time.perf_counter()
        pace, first = None, None
        try:
            self.start(sample(0), sample(n))
            self.setup_wall_s = time.perf_counter() - t0
            first = self.plant.steps
            pace = Pacer(n * self.dt_s, starts=[]) if self.config.paced else None
            for j in range(cycles):
                if pace is not None:
                    pace.wait(j)
                    pace.start(j)
                self.cycle(sample((j + 2) * n))
                if pace is not None:
                    pace.done(j)
                if progress is not None:
                    progress.update(1)
        finally:
            if first is not None:  # the plan's reference at each step the plan's cycles ran (not the settling's)
                self.trace.q_ref = plan.q[np.minimum(np.arange(first + 1, self.plant.steps + 1) - first, m - 1)]
            if pace is not None:
                self.jitter_s, self.overruns, self.cycle_starts_s = pace.lateness, pace.overruns, pace.starts
            self.finish()

    def close(self) -> None:
        self.link.close()
        if self._owns_plant:
            self.plant.close()


class MasterRig:
    """Our master alone on a real bus (``waiter hil replay --no-emulators``): no plant and no drive
    emulators in this process; the drives are on the bus (hardware, or ``waiter hil drives`` in
    another process). ``close()`` when done.

    The bus cycle runs against the wall clock (``time.perf_counter``): each cycle is SYNC, the
    master's watch of every drive (``Master.sync``: quick stop of every axis on any drive's
    reaction, as in lock-step) and the setpoints of two cycles ahead, under the link's lock; the
    drives' frames arrive in the link's receive thread (``Link(receive_thread=True)``), so SDO
    waits for its answer as long as canopen allows while the cyclic sends never wait. A cycle that
    starts more than half a cycle late is re-based (the next SYNC follows at the nominal period, not
    in a burst) and counted. The cycle keeps running while drives are enabled and disabled
    (``Master.idle``), so a drive enabled first never loses SYNC while the others are walked.

    Before anything moves the master waits for every drive to answer SDO (``wait_s``), configures
    them, and refuses a plan whose start is more than ``START_TOLERANCE_RAD`` from where a drive
    stands (read by SDO, 0x6064).

    Args:
        scenario: the plan's scenario (limits written to the drives, the bus-load check).
        config: bus (a python-can interface, not the simulated wire), settings, frame faults
            (on the master's transmissions; drive faults need the emulators).
        q0: (6,) the plan's start, rad (the gains' operating point).
        wait_s: how long the drives may take to answer their first SDO request.
    """

    START_TOLERANCE_RAD = 0.01

    def __init__(self, scenario, config: HilConfig, q0, gains: CascadedPDGains | None = None, wait_s: float = 15.0):
        if config.bus.simulated or config.bus.is_virtual:
            raise RunnerError("--no-emulators: the drives must be on a bus other processes or hardware share "
                              "(--interface socketcan, remote, an adapter), not the in-process virtual one")
        if config.faults.drive_faults:
            raise RunnerError("--no-emulators: drive faults (drive:NODE@T) need the emulated drives (waiter hil drives "
                              "--fault drive:NODE@T injects them there)")
        self.scenario, self.config = scenario, config
        self.dt_s = scenario.plant.dt_s
        cycle = config.bus.cycle_s
        self.steps_per_cycle, self.load = cycle_steps_and_load(config, self.dt_s)
        self.wait_s = float(wait_s)
        self._t0 = time.perf_counter()
        self._run_t0: float | None = None
        self.faults = FrameFaults(config.faults, self.run_time_s, cycle) if config.faults.frames else None
        self.link = Link(config.bus, self.now_s, self.faults, wall_clock=True, receive_thread=True)
        model = scenario.robot_model(friction=False)
        self.q_min_rad, self.q_max_rad = model.q_min_rad, model.q_max_rad
        try:
            self.master = Master(self.link, NODE_IDS, scenario.limits.tau_max_nm, model.q_min_rad, model.q_max_rad,
                                 cycle, shared_object_dictionaries())
        except BaseException:
            self.link.close()
            raise
        self.master.idle = self._keep_cycle
        for node in self.master.nodes:  # a peer process on a busy machine may answer late; canopen waits 0.3 s
            node.sdo.RESPONSE_TIMEOUT = SDO_TIMEOUT_S
        self.master.confirm_timeout_s = SDO_TIMEOUT_S
        self.gains = gains if gains is not None else default_gains(model, np.asarray(q0, float), self.dt_s)
        # per bus cycle, as the master saw it (``loop.Trace``, with the plan's setpoint); no plant here
        self.trace = Trace(len(NODE_IDS), dt_s=self.dt_s, setpoints=True)
        self.lateness_s: list[float] = []
        self.cycle_starts_s: list[float] = []
        self.overruns = 0
        self.rebased = 0
        self.setup_wall_s = 0.0
        self.start_q_rad: list[float] | None = None
        self._hold = None
        self._next_s = math.inf

    # --- time ---------------------------------------------------------------------------------
    def now_s(self) -> float:
        """Wall-clock time since the rig was built, s (heartbeats, events, the master's watch)."""
        return time.perf_counter() - self._t0

    def run_time_s(self) -> float:
        """Time since the first cycle of the plan (0 before), s: fault windows count from there."""
        return 0.0 if self._run_t0 is None else time.perf_counter() - self._run_t0

    # --- phases -------------------------------------------------------------------------------
    def wait_for_drives(self) -> None:
        """Every drive answers an SDO upload of 0x1000 within ``wait_s`` (it may still be starting)."""
        import canopen

        deadline = time.monotonic() + self.wait_s
        for node in self.master.nodes:
            while True:
                try:
                    node.sdo[0x1000].raw  # noqa: B018 - an SDO upload: is the drive there?
                    break
                except (canopen.SdoCommunicationError, canopen.SdoAbortedError) as exc:
                    if time.monotonic() > deadline:
                        raise MasterError(f"drive {node.id} does not answer SDO on {self.config.bus.interface} "
                                          f"{self.config.bus.channel} within {self.wait_s:g} s ({exc})") from None

    def check_start(self, q0) -> None:
        """The plan starts where the drives stand (0x6064 by SDO), within START_TOLERANCE_RAD."""
        import canopen

        from .units import POSITION_UNIT_RAD

        actual = []
        for node in self.master.nodes:
            try:
                actual.append(int(node.sdo[0x6064].raw) * POSITION_UNIT_RAD)
            except (canopen.SdoCommunicationError, canopen.SdoAbortedError) as exc:
                raise MasterError(f"drive {node.id}: position actual 0x6064 unreadable: {exc}") from None
        self.start_q_rad = actual
        off = np.abs(np.asarray(actual) - np.asarray(q0, float))
        j = int(np.argmax(off))
        if off[j] > self.START_TOLERANCE_RAD:
            raise MasterError(f"drive {self.master.nodes[j].id} stands at {actual[j]:+.4f} rad, the plan starts at "
                              f"{q0[j]:+.4f} rad ({off[j]:.4f} rad apart, more than {self.START_TOLERANCE_RAD:g}): "
                              "move the axis or start the drives at the plan's pose (waiter hil drives --plan)")

    def _keep_cycle(self) -> None:
        """While a transition waits for its confirmation: the cycle (SYNC, the held setpoint) if due."""
        now = time.perf_counter()
        if now < self._next_s:
            time.sleep(min(2e-4, self._next_s - now))
            return
        self._next_s = max(self._next_s + self.config.bus.cycle_s, now + 0.5 * self.config.bus.cycle_s)
        with self.link.lock:
            self.master.sync()
            if self._hold is not None and not self.master.stopping:
                self.master.send_setpoints(*self._hold)

    def run_plan(self, plan, progress=None) -> None:
        """Wait for the drives, configure, enable, stream ``plan`` paced to the wall clock, hold
        for settle_s, then bring the drives back to SWITCH ON DISABLED (``finish``)."""
        n = self.steps_per_cycle
        m = len(plan.t)
        cycle = self.config.bus.cycle_s
        cycles = int(np.ceil((m - 1) / n)) + int(np.ceil(self.config.settle_s / cycle))

        def sample(k):
            k = min(k, m - 1)
            return plan.q[k], plan.qd[k], plan.tau_ff[k]

        t0 = time.perf_counter()
        try:
            self.wait_for_drives()
            self.master.configure(self.gains, self.config.settings)
            self.check_start(plan.q[0])
            with self.link.lock:
                self.master.send_setpoints(*sample(0))
            self._hold = sample(0)
            self._next_s = time.perf_counter()
            self.master.enable(real_bus=True)
            with self.link.lock:
                self.master.send_setpoints(*sample(n))
            self._hold = sample(n)
            self.setup_wall_s = time.perf_counter() - t0
            start = self._run_t0 = max(time.perf_counter(), self._next_s)
            # never spinning (the receive thread needs the GIL); more than half a cycle late: re-based
            pace = Pacer(cycle, start, lateness=self.lateness_s, starts=self.cycle_starts_s,
                         rebase_late_s=0.5 * cycle, coarse_s=2e-3, early_s=5e-4, spin=False)
            for j in range(cycles):
                pace.wait(j)
                pace.start(j)
                self.rebased = pace.rebased
                self._cycle(sample((j + 2) * n), plan.q[min(j * n, m - 1)])
                pace.done(j)
                self.overruns = pace.overruns
                if progress is not None:
                    progress.update(1)
                if self.link.receive_error is not None and self.master.stopping:
                    break
            self._hold = sample(m - 1)
        finally:
            self.finish()

    def _cycle(self, setpoint, q_plan) -> None:
        with self.link.lock:
            if self.faults is not None:
                self.link.release_delayed()
            self.master.sync()
            if setpoint is not None and not self.master.stopping and "master" not in self.link.bus_off:
                self.master.send_setpoints(*setpoint)
                self._hold = setpoint
            self.trace.cycle(self.run_time_s(), [int(node.tpdo_values.get(0x6041, 0)) for node in self.master.nodes],
                             self.master.position_actual_rad, q_plan)
        self._next_s = time.perf_counter() + self.config.bus.cycle_s

    def finish(self) -> None:
        """Ramps still running (a quick stop, a fault reaction) run to their end under SYNC (at most
        STOP_WAIT_S), then every drive that can is disabled; best effort after a failure."""
        master = self.master
        busy = ("QUICK STOP ACTIVE", "FAULT REACTION ACTIVE")
        end = time.perf_counter() + STOP_WAIT_S
        if self._run_t0 is None:
            self._run_t0 = time.perf_counter()
        while (time.perf_counter() < end and "master" not in self.link.bus_off
               and any(s in busy for s in master.states())):
            self._keep_cycle()
        if "master" not in self.link.bus_off and self.link.receive_error is None:
            master.disable()  # the cycle goes on at its cadence meanwhile (Master.idle)

    def trace_arrays(self) -> dict:
        """Per bus cycle, as the master saw it: cycle_t_s, statusword, position_actual (the drives'
        latest answer), setpoint_q (the plan at that cycle's SYNC); the per-step keys are empty (no
        plant here)."""
        return self.trace.arrays()

    def close(self) -> None:
        self.link.close()
