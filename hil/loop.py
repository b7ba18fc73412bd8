"""What the three run loops share: the lock-step or paced rig (``runner.HilRig.run_plan``), our
master alone (``runner.MasterRig.run_plan``) and the drives server (``drive.server.DriveServer.run``).

- ``Pacer``: a loop's periods (bus cycles, plant steps) against ``time.perf_counter``: period k is
  due at t0 + k * period; it sleeps to that time, records how late each period began, the
  cycle-to-cycle jitter, the periods that overran, and (optionally) re-bases a period that starts
  far behind instead of sending the missed ones in a burst.
- ``Series``: a scalar series of any length in bounded memory, its statistics exact to 1 us.
- ``Trace``: what a run recorded, per plant step, per bus cycle and per cup sample, in chunks of
  rows; with ``keep_s`` a ring of the last chunks, whose dropped rows still count in ``folded``
  (steps, saturated steps, torque ratio, joint extremes) and in the cups' maxima. ``arrays()``
  gives ``hil_trace.npz``'s keys.

The CAN log's path (its suffix picks the format) is ``bus.can_log_path``.
"""
from __future__ import annotations

import time
from collections import deque

import numpy as np

CHUNK_STEPS = 2_500      # the trace grows in chunks of 1 s of plant time (one chunk's fold: < 0.5 ms)
CYCLE_CHUNK = 500        # ... and of 500 bus cycles, 100 cup samples
CUP_CHUNK = 100
HIST_MAX_US = 1_000_000  # timing histograms: 1 us bins up to 1 s


class Pacer:
    """Wall-clock pacing of a loop's periods: period k is due at ``t0_s + k * period_s``.

    ``wait(k)`` sleeps to its due time: in slices while more than ``coarse_s`` is left (waking
    ``early_s`` ahead), then spinning (``spin``) or sleeping the rest. ``start(k)`` records how
    late period k began (``lateness``), its start (``starts``, if a list is given) and the
    cycle-to-cycle jitter, start minus the last start minus the period (``jitter``, if given); a
    period that began more than ``rebase_late_s`` late re-bases the schedule (``rebased``).
    ``done(k)`` counts an overrun when period k ends after period k + 1 was due. The sinks are
    anything with ``append`` (lists, ``Series``).
    """

    def __init__(self, period_s: float, t0_s: float | None = None, *, lateness=None, starts=None, jitter=None,
                 rebase_late_s: float = np.inf, coarse_s: float = 2e-4, early_s: float = 1e-4, spin: bool = True):
        self.period_s = float(period_s)
        self.t0_s = time.perf_counter() if t0_s is None else float(t0_s)
        self.lateness = [] if lateness is None else lateness
        self.starts, self.jitter = starts, jitter
        self.rebase_late_s, self.coarse_s, self.early_s, self.spin = rebase_late_s, coarse_s, early_s, spin
        self.overruns = 0
        self.rebased = 0
        self.max_late_s = 0.0
        self._last_start_s: float | None = None

    def due_s(self, k: int) -> float:
        """When period ``k`` is due (perf_counter s)."""
        return self.t0_s + k * self.period_s

    def wait(self, k: int) -> None:
        target = self.due_s(k)
        while (remaining := target - time.perf_counter()) > 0:
            if remaining > self.coarse_s:
                time.sleep(remaining - self.early_s)
            elif not self.spin:
                time.sleep(remaining)

    def start(self, k: int) -> float:
        """Period ``k`` begins now: record it; returns how late it began, s."""
        now = time.perf_counter()
        late = now - self.due_s(k)
        self.lateness.append(late)
        if late > self.max_late_s:
            self.max_late_s = late
        if self.starts is not None:
            self.starts.append(now)
        if self.jitter is not None and self._last_start_s is not None:
            self.jitter.append(now - self._last_start_s - self.period_s)
        self._last_start_s = now
        if late > self.rebase_late_s:  # behind: re-base rather than run the missed periods in a burst
            self.t0_s += late
            self.rebased += 1
        return late

    def done(self, k: int) -> None:
        if time.perf_counter() > self.due_s(k + 1):
            self.overruns += 1


def cycle_jitter_stats(starts_s, cycle_s: float) -> dict:
    """Cycle-to-cycle jitter: |period - cycle| of consecutive cycle starts, p50, p99 and max in us."""
    if len(starts_s) < 2:
        return {"periods": 0}
    a = np.abs(np.diff(np.asarray(starts_s)) - cycle_s) * 1e6
    return {"periods": int(a.size), "p50_us": float(np.median(a)), "p99_us": float(np.percentile(a, 99)),
            "max_us": float(a.max())}


def jitter_stats(lateness_s) -> dict:
    """Median, p99 and max of the cycles' start lateness against the fixed schedule, in us."""
    if not len(lateness_s):
        return {"cycles": 0}
    a = np.asarray(lateness_s) * 1e6
    return {"cycles": int(a.size), "median_us": float(np.median(a)), "p99_us": float(np.percentile(a, 99)),
            "max_us": float(a.max())}


class Series:
    """A scalar series of any length in bounded memory, its statistics exact to 1 us: values are
    buffered in a chunk, and each full chunk is folded into a histogram of 1 us bins (up to
    HIST_MAX_US; beyond, only counted and the maximum kept)."""

    def __init__(self, chunk: int = CHUNK_STEPS):
        self._buf = np.empty(chunk)
        self._i = 0
        self._hist = np.zeros(HIST_MAX_US + 1, np.int64)
        self.n = 0
        self.max_abs = 0.0

    def __len__(self) -> int:
        return self.n + self._i

    def append(self, value: float) -> None:
        if self._i == len(self._buf):
            self._fold()
        self._buf[self._i] = value
        self._i += 1

    def _fold(self) -> None:
        a = np.abs(self._buf[:self._i]) * 1e6
        if a.size:
            self.max_abs = max(self.max_abs, float(a.max()))
            # in place, touching only the chunk's bins (a bincount of the whole range would allocate
            # and add 8 MB: a 10-20 ms stall of the loop)
            np.add.at(self._hist, np.minimum(a, HIST_MAX_US).astype(np.int64), 1)
            self.n += a.size
        self._i = 0

    def count_above(self, limit: float) -> int:
        """How many values exceeded ``limit`` (same unit as appended) so far."""
        self._fold()
        return int(self._hist[int(np.floor(limit * 1e6)) + 1:].sum()) if limit * 1e6 < HIST_MAX_US else 0

    def stats(self) -> dict:
        """n, p50, p99 and max of |value| in us (percentiles to the 1 us bin)."""
        self._fold()
        if not self.n:
            return {"n": 0}
        cum = np.cumsum(self._hist)
        pct = {q: float(np.searchsorted(cum, q / 100.0 * self.n)) for q in (50, 99)}
        return {"n": int(self.n), "p50_us": pct[50], "p99_us": pct[99], "max_us": self.max_abs}


class Rows:
    """Fixed-width float rows in chunks, of which the last ``keep`` are kept (a ring; None: all);
    ``on_drop`` sees each chunk that leaves it."""

    def __init__(self, width: int, chunk: int, keep: int | None = None, on_drop=None):
        self._chunks: deque = deque()
        self._buf = np.empty((chunk, width))
        self._i = 0
        self.keep, self.on_drop, self.dropped = (None if keep is None else max(1, keep)), on_drop, 0

    def __len__(self) -> int:
        return sum(len(c) for c in self._chunks) + self._i

    def row(self) -> np.ndarray:
        """The next row to fill in place."""
        if self._i == len(self._buf):
            self._chunks.append(self._buf)
            self._buf, self._i = np.empty_like(self._buf), 0
            if self.keep is not None and len(self._chunks) >= self.keep:
                old = self._chunks.popleft()
                self.dropped += len(old)
                if self.on_drop is not None:
                    self.on_drop(old)
        r = self._buf[self._i]
        self._i += 1
        return r

    def tail(self, n: int) -> np.ndarray:
        """The last ``n`` rows (a copy)."""
        parts, need = [self._buf[max(0, self._i - n):self._i]], n - min(n, self._i)
        for chunk in reversed(self._chunks):
            if need <= 0:
                break
            parts.insert(0, chunk[max(0, len(chunk) - need):])
            need -= min(need, len(chunk))
        return np.concatenate(parts)

    def array(self) -> np.ndarray:
        return np.concatenate(list(self._chunks) + [self._buf[:self._i]])


class Trace:
    """What a run recorded (``hil_trace.npz``), SI units: per plant step (``step``: t_s, q, qd,
    tau_nm), per bus cycle (``cycle``: cycle_t_s, statusword, position_actual as the master
    received it or the plant's joints at SYNC, and with ``setpoints`` setpoint_q, the plan at that
    cycle) and per cup sample (``cup``: cup_t_s, cup_slip_m in the tray's plane, cup_sink_m along
    -z of E); ``q_ref`` per step is set by the run (empty: no reference).

    With ``keep_s`` only the last ``keep_s`` of plant time (at least) is kept, a ring of chunks;
    what the checks and figures need about the whole run is kept exactly as chunks leave it
    (``folded``: steps, saturated steps, the largest torque ratio against ``tau_max_nm``, each
    joint's extremes) and the cups' largest slip and sink (``max_slip_m``, ``max_sink_m``,
    updated at every sample). Without it everything is kept.
    """

    def __init__(self, n_axes: int, n_cups: int = 0, *, dt_s: float = 4e-4, keep_s: float | None = None,
                 tau_max_nm=None, setpoints: bool = False):
        self.n, self.n_cups = n_axes, n_cups
        self.tau_max_nm = None if tau_max_nm is None else np.asarray(tau_max_nm, float)
        keep = None if keep_s is None else int(np.ceil(keep_s / (CHUNK_STEPS * dt_s))) + 1
        self.steps = Rows(1 + 3 * n_axes, CHUNK_STEPS, keep, self._fold_steps)
        self.cycles = Rows(1 + (3 if setpoints else 2) * n_axes, CYCLE_CHUNK, keep)
        self.cups = Rows(1 + 2 * n_cups, CUP_CHUNK, keep)
        self.setpoints = setpoints
        self.q_ref = np.zeros((0, n_axes))
        self.folded = {"steps": 0, "saturated_steps": 0, "torque_ratio": np.zeros(n_axes),
                       "q_min": np.full(n_axes, np.inf), "q_max": np.full(n_axes, -np.inf)}
        self.max_slip_m = np.zeros(n_cups)
        self.max_sink_m = np.zeros(n_cups)

    def step(self, t_s: float, q, qd, tau) -> None:
        row, n = self.steps.row(), self.n
        row[0] = t_s
        row[1:1 + n] = q
        row[1 + n:1 + 2 * n] = qd
        row[1 + 2 * n:] = tau

    def cycle(self, t_s: float, statusword, position, setpoint=None) -> None:
        row, n = self.cycles.row(), self.n
        row[0] = t_s
        row[1:1 + n] = statusword
        row[1 + n:1 + 2 * n] = position
        if self.setpoints:
            row[1 + 2 * n:] = setpoint

    def cup(self, t_s: float, slip, sink) -> None:
        row, c = self.cups.row(), self.n_cups
        row[0] = t_s
        row[1:1 + c] = slip
        row[1 + c:] = sink
        np.maximum(self.max_slip_m, slip, out=self.max_slip_m)
        np.maximum(self.max_sink_m, np.abs(sink), out=self.max_sink_m)

    def recent_steps(self, k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(q, qd, tau_nm) of the last ``k`` plant steps, (k, n) each."""
        rows, n = self.steps.tail(k), self.n
        return rows[:, 1:1 + n], rows[:, 1 + n:1 + 2 * n], rows[:, 1 + 2 * n:]

    def _fold_steps(self, chunk: np.ndarray) -> None:
        n, f = self.n, self.folded
        q, tau = chunk[:, 1:1 + n], np.abs(chunk[:, 1 + 2 * n:])
        f["steps"] += len(chunk)
        np.minimum(f["q_min"], q.min(axis=0), out=f["q_min"])
        np.maximum(f["q_max"], q.max(axis=0), out=f["q_max"])
        if self.tau_max_nm is not None:
            f["saturated_steps"] += int(np.count_nonzero((tau >= self.tau_max_nm).any(axis=1)))
            np.maximum(f["torque_ratio"], tau.max(axis=0) / self.tau_max_nm, out=f["torque_ratio"])

    def arrays(self) -> dict:
        steps, cycles, cups = self.steps.array(), self.cycles.array(), self.cups.array()
        n, c = self.n, self.n_cups
        out = {"t_s": steps[:, 0].copy(), "q": steps[:, 1:1 + n].copy(), "qd": steps[:, 1 + n:1 + 2 * n].copy(),
               "tau_nm": steps[:, 1 + 2 * n:].copy(), "q_ref": np.asarray(self.q_ref, float).reshape(-1, n),
               "cycle_t_s": cycles[:, 0].copy(), "statusword": cycles[:, 1:1 + n].astype(np.int64),
               "position_actual": cycles[:, 1 + n:1 + 2 * n].copy(),
               "cup_t_s": cups[:, 0].copy(), "cup_slip_m": cups[:, 1:1 + c].copy(),
               "cup_sink_m": cups[:, 1 + c:].copy()}
        if self.setpoints:
            out["setpoint_q"] = cycles[:, 1 + 2 * n:].copy()
        return out
