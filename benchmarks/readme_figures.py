"""Re-measure the figures README.md and docs/*.md quote from the code, and name the stale ones.

Each figure is one record (``QUOTES``): where the text quotes it (a file and a regular expression
whose ``{v}`` is the quoted number, or a markdown table's row and column), the measurement that
gives it (a key of ``SOURCES``, run once however many figures it feeds) and how to read the value
from that measurement's result. A figure is stale when the measurement differs from the text by
more than half a unit of the text's last quoted digit (487.5 % against "471 %"; 0.9473 against
"0.95" is not). Timings are printed beside the others and never compared.

Three tiers of measurements:
- ``--quick`` (some 30 s): the bus loads (``waiter hil busload``) and the plan ratios, t_e and tilts
  at the four jerk weights of the k table (``waiter plan --k-jerk K``, nominal model);
- default (some 3 min), besides: the demo (``waiter demo``: identification, tracking errors, the HIL
  replay, slip), ``waiter hil replay PLAN`` as it comes on a nominal and an identified plan, the
  robust plan, ``benchmarks/mpc.py`` and the env's observation bounds;
- ``--full``, besides: the 40-world benches the tables quote (some 20 min). ``--bench LABEL=DIR``
  reads a bench's ``bench.csv`` from DIR instead of running it; ``--only`` runs some measurements.
The planner-against-RL table is not checked: the README says it was measured on earlier code.

Prints one line per figure (file:line, what, quoted, measured, status), then one JSON object as
its last line. Exits 1 when a figure is stale or could not be measured (each named on stderr),
2 on bad input (a missing file, an anchor that no longer finds its figure: one line).

    python benchmarks/readme_figures.py [--quick | --full] [--only SOURCES] [--bench LABEL=DIR ...] [--keep DIR]
"""
from __future__ import annotations

import argparse
import csv
import json
import math
import re
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

# benchmarks/hil.py beside this script would shadow the hil package
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).resolve().parent]

ROOT = Path(__file__).resolve().parents[1]
WAITER = [sys.executable, "-c", "import sys, waiter_cli; sys.exit(waiter_cli.main())"]
NUMBER = r"(?P<v>\d+(?:\.\d+)?(?:e[-+]?\d+)?)"
TIERS = ("quick", "default", "full")


class FigureError(Exception):
    """Bad input: a file, an anchor or an argument; one line, exit 2."""


class MeasureError(Exception):
    """A measurement that did not run: its figures are unmeasured, exit 1."""


# ---------------------------------------------------------------------------------------------
# Records


@dataclass(frozen=True)
class Quote:
    """One figure as the text quotes it and the measurement it comes from.

    ``anchor`` is a regular expression in which ``{v}`` stands for the quoted number; it must match
    exactly once in ``file``. With ``row`` and ``column`` set instead, the figure is the first number
    in that cell of a markdown table: ``row`` a regular expression matching exactly one table line,
    ``column`` the start of its column's header. ``pick`` takes the source's result (a dict) to the
    value in the text's own units. ``timing``: reported, never compared."""

    what: str
    file: str
    source: str
    pick: Callable[[dict], float]
    anchor: str | None = None
    row: str | None = None
    column: str | None = None
    timing: bool = False

    def __post_init__(self):
        if (self.anchor is None) == (self.row is None) or (self.row is None) != (self.column is None):
            raise ValueError(f"{self.what!r}: give an anchor, or a row and a column")


@dataclass(frozen=True)
class Located:
    quote: Quote
    line: int
    text: str  # the quoted number as written

    @property
    def where(self) -> str:
        return f"{self.quote.file}:{self.line}"


@dataclass(frozen=True)
class Source:
    """A measurement: ``run(ctx)`` returns a dict the figures pick from; ``tier`` is the cheapest
    mode that runs it."""

    tier: str
    run: Callable[["Context"], dict]
    label: str


class Context:
    """What the sources share: a scratch folder, the results of sources already run, given bench folders."""

    def __init__(self, scratch: Path, benches: dict[str, Path]):
        self.scratch = scratch
        self.benches = benches
        self.results: dict[str, dict | MeasureError] = {}

    def get(self, name: str) -> dict:
        if name not in self.results:
            try:
                self.results[name] = SOURCES[name].run(self)
            except MeasureError as e:
                self.results[name] = e
        result = self.results[name]
        if isinstance(result, MeasureError):
            raise result
        return result


# ---------------------------------------------------------------------------------------------
# Measurements


def waiter(*args: str, ok_codes: tuple[int, ...] = (0,)) -> subprocess.CompletedProcess:
    """``waiter ARGS`` of this checkout, as a subprocess; MeasureError on an unexpected exit code."""
    proc = subprocess.run([*WAITER, *args], cwd=ROOT, capture_output=True, text=True)
    if proc.returncode not in ok_codes:
        last = (proc.stderr.strip().splitlines() or ["no output"])[-1]
        raise MeasureError(f"waiter {' '.join(args)}: exit {proc.returncode}: {last}")
    return proc


def last_json(text: str, what: str) -> dict:
    for line in reversed(text.strip().splitlines()):
        if line.startswith("{"):
            try:
                return json.loads(line)
            except json.JSONDecodeError:
                break
    raise MeasureError(f"{what}: no JSON object in its output")


def read_json(path: Path) -> dict:
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise MeasureError(f"{path}: {e}") from None


def busload(cycle_ms: str) -> Source:
    def run(ctx: Context) -> dict:  # exit 2 is the refusal of a cycle that does not fit; the figures are on stdout
        return last_json(waiter("hil", "busload", "--cycle-ms", cycle_ms, ok_codes=(0, 2)).stdout, "busload")
    return Source("quick", run, f"waiter hil busload --cycle-ms {cycle_ms}")


def plan_source(k: str, level_check: bool = False) -> Source:
    def run(ctx: Context) -> dict:
        out = ctx.scratch / f"plan_k{k}"
        t0 = time.perf_counter()
        waiter("plan", "--k-jerk", k, "--no-plots", *([] if level_check else ["--no-level-check"]), "--out", str(out))
        return {**read_json(out / "plan.json"), "npz": str(out / "plan.npz"), "command_s": time.perf_counter() - t0}
    return Source("quick", run, f"waiter plan --k-jerk {k}")


def robust_plan(ctx: Context) -> dict:
    out = ctx.scratch / "plan_robust"
    waiter("plan", "--robust", "--no-plots", "--no-level-check", "--out", str(out))
    return read_json(out / "plan.json")


def demo(ctx: Context) -> dict:
    out = ctx.scratch / "demo"
    t0 = time.perf_counter()
    waiter("demo", "--out", str(out))
    wall_s = time.perf_counter() - t0
    runs = sorted(p for p in out.iterdir() if p.is_dir())
    if not runs:
        raise MeasureError(f"waiter demo wrote no run folder under {out}")
    d = runs[-1]
    return {"wall_s": wall_s, "dir": str(d), "identified": read_json(d / "identification" / "identified.json"),
            "plan": read_json(d / "plan" / "plan.json"), "plan_light_k": read_json(d / "plan_light_k" / "plan.json"),
            "run": read_json(d / "run" / "run.json"), "compare": read_json(d / "run" / "compare.json"),
            "hil": read_json(d / "hil" / "hil.json")}


def hil_as_it_comes(ctx: Context) -> dict:
    out = ctx.scratch / "hil_plan"
    waiter("hil", "replay", ctx.get("plan_1e-5")["npz"], "--out", str(out))
    return read_json(out / "hil.json")


def hil_demo_plan(ctx: Context) -> dict:
    """``waiter hil replay PLAN`` as it comes on the demo's plan, which is the identified model's."""
    out = ctx.scratch / "hil_demo_plan"
    waiter("hil", "replay", str(Path(ctx.get("demo")["dir"]) / "plan" / "plan.npz"), "--out", str(out))
    return read_json(out / "hil.json")


def env_bounds(ctx: Context) -> dict:
    code = ("import json, gymnasium as gym, waiter_env\n"
            "env = gym.make('waiter_env/Waiter-v0')\n"
            "sp = env.observation_space\n"
            "print(json.dumps({'high': [float(v) for v in sp.high], 'low': [float(v) for v in sp.low],"
            " 'max_episode_steps': env.spec.max_episode_steps,"
            " 'render_fps': env.unwrapped.metadata['render_fps']}))\n"
            "env.close()\n")
    proc = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True)
    if proc.returncode:
        raise MeasureError(f"the env's observation space: {(proc.stderr.strip().splitlines() or ['?'])[-1]}")
    return last_json(proc.stdout, "the env's observation space")


def mpc_benchmark(ctx: Context) -> dict:
    proc = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "mpc.py")], cwd=ROOT, capture_output=True,
                          text=True)
    if proc.returncode not in (0, 1):  # 1: a missed target, still measured
        raise MeasureError(f"benchmarks/mpc.py: exit {proc.returncode}")
    return last_json(proc.stdout, "benchmarks/mpc.py")["worlds"]


def bench(label: str, args: tuple[str, ...], rows_from: str | None = None) -> Source:
    """A ``waiter bench`` run's rows by method, from ``--bench LABEL=DIR`` or run here (--full);
    ``rows_from``: another bench's rows beside them (the oracle a method-only run is compared with)."""
    def run(ctx: Context) -> dict:
        d = ctx.benches.get(label)
        if d is None:
            d = ctx.scratch / f"bench_{label}"
            waiter("bench", *args, "--out", str(d))
        try:
            with open(d / "bench.csv", newline="") as f:
                rows = list(csv.DictReader(f))
        except OSError as e:
            raise MeasureError(f"bench {label}: {e}") from None
        own = {r["method"]: {k: _float(v) for k, v in r.items()} for r in rows if r.get("family") == "all"}
        return {**(ctx.get(rows_from) if rows_from else {}), **own}
    return Source("full", run, f"waiter bench {' '.join(args)}")


def _float(v: str) -> float | str:
    try:
        return float(v)
    except ValueError:
        return v


UNCERTAIN = ("--families", "uncertain", "--episodes", "40")
PLANNING = "planner,planner-robust,oracle"
SOURCES: dict[str, Source] = {
    "busload_0.4": busload("0.4"),
    "busload_2": busload("2"),
    "busload_4": busload("4"),
    "plan_1e-5": plan_source("1e-5", level_check=True),
    "plan_3e-6": plan_source("3e-6"),
    "plan_1e-6": plan_source("1e-6"),
    "plan_1e-7": plan_source("1e-7"),
    "robust": Source("default", robust_plan, "waiter plan --robust"),
    "demo": Source("default", demo, "waiter demo"),
    "hil_plan": Source("default", hil_as_it_comes, "waiter hil replay PLAN"),
    "hil_demo_plan": Source("default", hil_demo_plan, "waiter hil replay PLAN (the demo's plan)"),
    "env": Source("default", env_bounds, "gym.make('waiter_env/Waiter-v0')"),
    "mpc": Source("default", mpc_benchmark, "python benchmarks/mpc.py"),
    "uncertain_0": bench("uncertain_0", (*UNCERTAIN, "--seed", "0", "--methods", f"{PLANNING},toppra")),
    "uncertain_2": bench("uncertain_2", (*UNCERTAIN, "--seed", "2", "--methods", PLANNING)),
    "uncertain_mpc_0": bench("uncertain_mpc_0", (*UNCERTAIN, "--seed", "0", "--methods", "mpc"), "uncertain_0"),
    "uncertain_mpc_2": bench("uncertain_mpc_2", (*UNCERTAIN, "--seed", "2", "--methods", "mpc"), "uncertain_2"),
    "uncertain_rl_2": bench("uncertain_rl_2", (*UNCERTAIN, "--seed", "2", "--methods", "rl,rl-reference,toppra,naive")),
    "uncertain_residual_2": bench("uncertain_residual_2",
                                  (*UNCERTAIN, "--seed", "2", "--methods", "rl-residual,rl-residual-reference")),
    "uncertain_residual_told_2": bench("uncertain_residual_told_2", (
        *UNCERTAIN, "--seed", "2", "--methods", "rl-residual",
        "--residual-policy", "planners/assets/residual_ppo_waiter.zip")),
}


# ---------------------------------------------------------------------------------------------
# The figures


def pct(x: float) -> float:
    return 100.0 * x


def ratio_j1(d: dict) -> float:
    return d["constraint_ratio"]["torque_per_joint"][0]


def load(d: dict) -> float:
    return pct(d["load_worst"])


def _quotes() -> list[Quote]:
    R, D = "README.md", "docs/design.md"
    q: list[Quote] = [
        # bus loads
        Quote("bus load at 0.4 ms (refused)", R, "busload_0.4", load, anchor=r"refuses it at {v} % load"),
        Quote("bus load at 4 ms", R, "busload_4", load, anchor=r"cycle is 4 ms\n\({v} % worst-case load"),
        Quote("bus load at 2 ms", R, "busload_2", load, anchor=r"heartbeats; 2 ms would be {v} %\)"),
        Quote("bus load at 4 ms", D, "busload_4", load, anchor=r"default \({v} % worst-case load"),
        Quote("bus load at 2 ms", D, "busload_2", load, anchor=r"2 ms would be {v} %\)"),
        # the results table and the plan at the paper's k
        Quote("t_e at k = 1e-5", R, "plan_1e-5", lambda d: d["t_e"],
              row=r"^\| t_e \(s\), the paper's k", column="ours"),
        Quote("t_e at k = 1e-7", R, "plan_1e-7", lambda d: d["t_e"], row=r"^\| t_e \(s\), k = 1e-7", column="ours"),
        Quote("joint 1 torque / 90 % limit at k = 1e-7 (%)", R, "plan_1e-7", lambda d: pct(ratio_j1(d)),
              anchor=r"its torque at {v} % of it\)"),
        Quote("largest tilt (deg)", R, "plan_1e-5", lambda d: d["tilt_max_deg"], row=r"^\| largest tilt of the tray",
              column="ours"),
        Quote("cups' v_max (m/s)", R, "plan_1e-5", lambda d: d["cup_v_max_m_s"], row=r"^\| cups' v_max", column="ours"),
        Quote("cups' a_max (m/s^2)", R, "plan_1e-5", lambda d: d["cup_a_max_m_s2"], row=r"^\| cups' a_max",
              column="ours"),
        Quote("TOPP-RA level t_e", R, "plan_1e-5", lambda d: d["level_tray"]["toppra_t_e"],
              row=r"^\| TOPP-RA, tray held",
              column="ours"),
        Quote("level OCP t_e", R, "plan_1e-5", lambda d: d["level_tray"]["ocp_t_e"],
              anchor=r"\(our OCP held level: {v}\)"),
        Quote("active share of the motion (%)", R, "plan_1e-5", lambda d: pct(d["active_fraction"]),
              anchor=r"limit for {v} % of the motion"),
        Quote("joint 1 torque / limit at k = 1e-5 (%)", R, "plan_1e-5", lambda d: pct(ratio_j1(d)),
              anchor=r"joint 1's torque peaks at {v} % of its"),
        # the robust plan
        Quote("nominal plan t_e", R, "plan_1e-5", lambda d: d["t_e"], row=r"^\| nominal plan \(mu", column="t_e"),
        Quote("nominal plan, time to plan (s)", R, "plan_1e-5", lambda d: d["solver"]["wall_s"],
              anchor=r"\| 1\.616 \| {v} s to plan", timing=True),
        Quote("robust plan t_e", R, "robust", lambda d: d["t_e"], row=r"^\| robust plan over", column="t_e"),
        Quote("robust / nominal t_e", R, "robust", lambda d: d["robust"]["t_e_ratio"], anchor=r"\| 1\.692 \(x{v}\)"),
        Quote("robust plan, time to plan (s)", R, "robust", lambda d: d["solver"]["wall_s"],
              anchor=r"\| {v} s to plan, the",
              timing=True),
        Quote("robust IPOPT iterations", R, "robust", lambda d: d["solver"]["iterations"],
              anchor=r"\({v} IPOPT iterations instead"),
    ]
    for name, key in (("mu", "mu"), ("cup position", "cup_position_m"), ("fill height", "com_height_factor"),
                      ("cup mass", "cup_mass_factor")):
        q.append(Quote(f"robust cost to first order, {name} (ms)", R, "robust",
                       lambda d, key=key: 1e3 * d["robust"]["cost_first_order_s"][key],
                       anchor=rf"[|,] {name} {{v}} ms"))
    # the k table
    for k, col in (("1e-5", "1e-5"), ("3e-6", "3e-6"), ("1e-6", "1e-6"), ("1e-7", "1e-7")):
        src = f"plan_{k}"
        q += [Quote(f"k table t_e at k = {k}", R, src, lambda d: d["t_e"], row=r"^  \| t_e \(s\) \|", column=col),
              Quote(f"k table joint 1 torque at k = {k}", R, src, ratio_j1, row=r"^  \| joint 1 torque / 90 %",
                    column=col),
              Quote(f"k table largest tilt at k = {k}", R, src, lambda d: d["tilt_max_deg"],
                    row=r"^  \| largest tilt \(deg\) \|", column=col)]
    # the demo: identification, tracking, HIL, slip
    def ver(key: str, f: Callable) -> Callable[[dict], float]:
        return lambda d: pct(f(d["identified"]["verification"][key]))

    def track(kind: str) -> Callable[[dict], float]:
        return lambda d: max((d["run"] if kind == "identified" else d["compare"][kind])["max_tracking_error_rad"])

    q += [
        Quote("demo wall time (s)", R, "demo", lambda d: d["wall_s"], anchor=r"the full run took\n{v} s here",
              timing=True),
        Quote("identified RMS error / Q_max, best joint (%)", R, "demo", ver("rel_rms_error", min),
              anchor=r"\| {v}-0\.33 % per joint"),
        Quote("identified RMS error / Q_max, worst joint (%)", R, "demo", ver("rel_rms_error", max),
              anchor=r"\| 0\.09-{v} % per joint"),
        Quote("nominal RMS error / Q_max, best joint (%)", R, "demo", ver("rel_rms_error_nominal", min),
              anchor=r"friction: {v}-3\.54 %"),
        Quote("nominal RMS error / Q_max, worst joint (%)", R, "demo", ver("rel_rms_error_nominal", max),
              anchor=r"friction: 0\.78-{v} %"),
        Quote("identified error on the fit's samples, best joint (%)", R, "demo", ver("rel_rms_error_moving", min),
              anchor=r"the fit uses it is {v}-"),
        Quote("identified error on the fit's samples, worst joint (%)", R, "demo", ver("rel_rms_error_moving", max),
              anchor=r"the fit uses it is [\d.]+-{v} %"),
        Quote("identified error, best joint (%), text", R, "demo", ver("rel_rms_error", min),
              anchor=r"identified error \({v}-"),
        Quote("identified error, worst joint (%), text", R, "demo", ver("rel_rms_error", max),
              anchor=r"identified error \([\d.]+-{v} %\)"),
        Quote("base parameters", R, "demo", lambda d: d["identified"]["n_base"], row=r"^\| base parameters",
              column="ours"),
        Quote("base parameters that matter", R, "demo",
              lambda d: len(d["identified"]["verification"]["base_param_error"]["significant"]),
              anchor=r"the {v} that matter"),
        Quote("their largest error (%)", R, "demo",
              lambda d: pct(d["identified"]["verification"]["base_param_error"]["max_abs_rel_error_significant"]),
              anchor=r"that matter within {v} %"),
        Quote("max tracking error, identified FF (rad)", R, "demo", track("identified"),
              anchor=r"identified FF {v} rad"),
        Quote("max tracking error, nominal FF (rad)", R, "demo", track("nominal"), anchor=r"nominal FF {v}, PD"),
        Quote("max tracking error, PD alone (rad)", R, "demo", track("none"), anchor=r"PD alone {v} \|"),
        Quote("HIL max tracking error, identified FF (rad)", R, "demo",
              lambda d: max(d["hil"]["max_tracking_error_rad"]),
              anchor=r"\| - \| {v} rad with the identified feed-forward"),
        Quote("HIL bus cycle of the demo (ms)", R, "demo", lambda d: 1e3 * d["hil"]["bus"]["cycle_s"],
              anchor=r"CiA 402 harness \({v} ms bus cycle\)"),
        Quote("HIL max tracking error, the identified plan as it comes (rad)", R, "hil_demo_plan",
              lambda d: max(d["max_tracking_error_rad"]),
                            anchor=r"as it comes gives {v} too on a plan of the identified"),
        Quote("HIL max tracking error, the nominal plan as it comes (rad)", R, "hil_plan",
              lambda d: max(d["max_tracking_error_rad"]),
                            anchor=r"; {v} rad \(joint 6\) as it comes on a plan of the nominal"),
        Quote("joint 1 torque / 90 % limit at k = 1e-5, identified model", R, "demo",
              lambda d: ratio_j1(d["plan"]), anchor=r"identified model asks {v} and"),
        Quote("joint 1 torque / 90 % limit at k = 1e-7, identified model", R, "demo",
              lambda d: ratio_j1(d["plan_light_k"]), anchor=r"identified model asks [\d.]+ and {v} at 1e-5"),
        Quote("cup slip in the plant (mm)", R, "demo", lambda d: 1e3 * max(d["run"]["max_cup_slip_m"]),
              anchor=r"\| none \| {v} / "),
        Quote("cup slip through HIL (mm)", R, "demo", lambda d: 1e3 * max(d["hil"]["max_cup_slip_m"]),
              anchor=r"\| none \| [\d.]+ / {v} \("),
        Quote("cup slip, PD alone (mm)", R, "demo", lambda d: 1e3 * max(d["compare"]["none"]["max_cup_slip_m"]),
              anchor=r"\(PD alone: {v}\)"),
        Quote("cups' sink (mm)", R, "demo", lambda d: 1e3 * max(d["run"]["max_cup_sink_m"]),
              anchor=r"settling \(sink\) {v} \|"),
        Quote("the demo's plan on the true robot, joint 1 torque / Table 3", R, "demo",
              lambda d: d["run"]["plan_on_true_robot"]["max_torque_ratio"][0], anchor=r"\({v} of joint 1's Table 3"),
        # the env (docs/env.md and the README)
        Quote("observation bound of s", "docs/env.md", "env", lambda d: d["high"][0], anchor=r"= \[0, {v}\] \| - \|"),
        Quote("observation bound of s_dot", "docs/env.md", "env", lambda d: d["high"][1],
              anchor=r"\(1 \+ path_margin\)\) = ±{v} \|"),
        Quote("observation bound of s_ddot", "docs/env.md", "env", lambda d: d["high"][2],
              anchor=r"s_dd_max = ±{v} \|"),
        Quote("observation bound of the wrist accelerations", "docs/env.md", "env", lambda d: d["high"][9],
              anchor=r"wrist_qdd_max = ±{v} \|"),
        Quote("observation bound of the cup offsets (m)", "docs/env.md", "env", lambda d: d["high"][24],
              anchor=r"failure_slip_m = ±{v} \|"),
        Quote("observation bound of t (s)", "docs/env.md", "env", lambda d: d["high"][32],
              anchor=r"max_episode_s\] = \[0, {v}\] \|"),
        Quote("registered max_episode_steps", "docs/env.md", "env", lambda d: d["max_episode_steps"],
              anchor=r"register `max_episode_steps = {v}`"),
        Quote("render_fps", "docs/env.md", "env", lambda d: d["render_fps"], anchor=r"1 / control_dt_s: {v}\n"),
        Quote("registered max_episode_steps", R, "env", lambda d: d["max_episode_steps"],
              anchor=r"register `max_episode_steps` = {v} "),
    ]
    # benchmarks/mpc.py's table
    for n, world, key in (("30", "nominal", "nominal"), ("30", "mu -20 %", "mu -20 %"), ("50", "nominal", "nominal"),
                          ("100", "nominal", "nominal"), ("250", "nominal", "nominal")):
        row = rf"^\| {n} \| {re.escape(world)} \|"

        def ep(d: dict, n=n, key=key) -> dict:
            if key not in d:
                raise MeasureError(f"benchmarks/mpc.py has no world {key!r} (worlds: {', '.join(d)})")
            return d[key][f"n={n}"]
        q += [Quote(f"mpc n={n} {world}: t_e", R, "mpc", lambda d, ep=ep: ep(d)["t_e_s"], row=row, column="t_e (s)"),
              Quote(f"mpc n={n} {world}: t_e / open loop's", R, "mpc",
                    lambda d, ep=ep: ep(d)["t_e_s"] / d["nominal"]["open_loop"]["t_e_s"], row=row, column="t_e / open"),
              Quote(f"mpc n={n} {world}: max slip (mm)", R, "mpc", lambda d, ep=ep: ep(d)["max_slip_mm"], row=row,
                    column="max slip"),
              Quote(f"mpc n={n} {world}: re-plan p50 (ms)", R, "mpc", lambda d, ep=ep: 1e3 * ep(d)["solve_p50_s"],
                    row=row, column="re-plan p50", timing=True)]
    q += [Quote("open-loop plan t_e in the env", R, "mpc", lambda d: d["nominal"]["open_loop"]["t_e_s"],
                anchor=r"\| t_e / open loop's {v} \|"),
          Quote("mpc on the nominal world, slower than open loop (%)", R, "mpc",
                lambda d: pct(d["nominal"]["n=30"]["t_e_s"] / d["nominal"]["open_loop"]["t_e_s"] - 1),
                anchor=r"nominal world it is {v} % slower"),
          Quote("mpc on the nominal world, t_e", R, "mpc", lambda d: d["nominal"]["n=30"]["t_e_s"],
                anchor=r"open-loop plan \({v} against"),
          Quote("open-loop plan t_e, text", R, "mpc", lambda d: d["nominal"]["open_loop"]["t_e_s"],
                anchor=r"open-loop plan \([\d.]+ against {v} s")]
    # the uncertain benches (40 worlds each)
    def col(method: str, key: str, scale: float = 1.0) -> Callable[[dict], float]:
        def pick(d: dict) -> float:
            if method not in d:
                raise MeasureError(f"the bench has no {method!r} row")
            return scale * d[method][key]
        return pick

    def over_oracle(method: str) -> Callable[[dict], float]:
        return lambda d: col(method, "t_e_mean_s")(d) / col("oracle", "t_e_mean_s")(d)

    for method in ("planner", "planner-robust", "oracle", "toppra"):
        row = rf"^\| `{re.escape(method)}`:"
        q += [Quote(f"uncertain seed 0, {method}: success (%)", R, "uncertain_0", col(method, "success_rate", 100),
                    row=row, column="success"),
              Quote(f"uncertain seed 0, {method}: mean t_e", R, "uncertain_0", col(method, "t_e_mean_s"), row=row,
                    column="mean t_e (s)"),
              Quote(f"uncertain seed 0, {method}: mean t_e / oracle's", R, "uncertain_0", over_oracle(method), row=row,
                    column="mean t_e / oracle"),
              Quote(f"uncertain seed 0, {method}: max slip (mm)", R, "uncertain_0", col(method, "max_slip_mm"), row=row,
                    column="max slip")]
    told_row = r", `--residual-policy [^|]*\| the same"  # the told worlds' residual on this family
    for source, methods, row_tail in (("uncertain_rl_2", ("rl", "rl-reference", "toppra", "naive"), r" \|"),
                                      ("uncertain_residual_2", ("rl-residual", "rl-residual-reference"), r" \|"),
                                      ("uncertain_residual_told_2", ("rl-residual",), told_row)):
        for method in methods:  # the uncertain family's table with every row (seed 2)
            row = rf"^\| `{re.escape(method)}`{row_tail}"
            q += [Quote(f"uncertain seed 2, {method}: success (%)", R, source, col(method, "success_rate", 100),
                        row=row, column="success"),
                  Quote(f"uncertain seed 2, {method}: mean t_e", R, source, col(method, "t_e_mean_s"), row=row,
                        column="mean t_e (s)"),
                  Quote(f"uncertain seed 2, {method}: max slip (mm)", R, source, col(method, "max_slip_mm"), row=row,
                        column="max slip")]
    q += [Quote("robustness's cost in t_e against the oracle (%)", R, "uncertain_0",
                lambda d: pct(over_oracle("planner-robust")(d) - 1), anchor=r"Robustness costs {v} % of t_e"),
          Quote("worlds the nominal plan loses (%)", R, "uncertain_0", lambda d: pct(1 - d["planner"]["success_rate"]),
                anchor=r"buys the {v} % of worlds"),
          Quote("worlds on which TOPP-RA slides a cup (%)", R, "uncertain_0",
                lambda d: pct(1 - d["toppra"]["success_rate"]), anchor=r"slides cups on {v} % of the worlds"),
          Quote("mpc re-plans, seed 0", R, "uncertain_mpc_0", col("mpc", "replans"), anchor=r"\({v} and \d+ re-plans"),
          Quote("mpc re-plans, seed 2", R, "uncertain_mpc_2", col("mpc", "replans"), anchor=r"\(\d+ and {v} re-plans"),
          Quote("mpc re-plans cut short, seed 0", R, "uncertain_mpc_0", col("mpc", "replans_unfinished"),
                anchor=r"none failed; {v} and \d+ cut short"),
          Quote("mpc re-plans cut short, seed 2", R, "uncertain_mpc_2", col("mpc", "replans_unfinished"),
                anchor=r"none failed; \d+ and {v} cut short")]
    for seed in ("2", "0"):
        for method in ("planner", "planner-robust", "mpc", "oracle"):
            row = rf"^\| {seed} \| (\*\*)?`{re.escape(method)}`"
            src = f"uncertain_mpc_{seed}" if method == "mpc" else f"uncertain_{seed}"
            q += [Quote(f"uncertain seed {seed} with mpc, {method}: success (%)", R, src,
                        col(method, "success_rate", 100), row=row, column="success"),
                  Quote(f"uncertain seed {seed} with mpc, {method}: mean t_e", R, src, col(method, "t_e_mean_s"),
                        row=row, column="mean t_e (s)"),
                  Quote(f"uncertain seed {seed} with mpc, {method}: mean t_e / oracle's", R, src, over_oracle(method),
                        row=row, column="mean t_e / oracle"),
                  Quote(f"uncertain seed {seed} with mpc, {method}: max slip (mm)", R, src, col(method, "max_slip_mm"),
                        row=row, column="max slip")]
    return q


QUOTES = _quotes()


# ---------------------------------------------------------------------------------------------
# Finding the quoted numbers


def locate(quote: Quote, text: str) -> Located:
    if quote.anchor is not None:
        try:
            pattern = re.compile(quote.anchor.replace("{v}", NUMBER), re.MULTILINE)
        except re.error as e:
            raise FigureError(f"{quote.file}: the anchor of {quote.what!r} is not a regular expression: {e}") from None
        hits = list(pattern.finditer(text))
        if len(hits) != 1:
            raise FigureError(f"{quote.file}: the anchor {quote.anchor!r} of {quote.what!r} matches "
                              f"{len(hits)} times (once expected)")
        return Located(quote, text.count("\n", 0, hits[0].start("v")) + 1, hits[0].group("v"))
    lines = text.splitlines()
    rows = [i for i, line in enumerate(lines) if re.search(quote.row, line)]
    if len(rows) != 1:
        raise FigureError(f"{quote.file}: the row {quote.row!r} of {quote.what!r} matches {len(rows)} lines "
                          f"(one table row expected)")
    i = rows[0]
    header = i
    while header > 0 and lines[header - 1].lstrip().startswith("|"):
        header -= 1
    heads = [c.strip() for c in lines[header].strip().strip("|").split("|")]
    cells = [c.strip() for c in lines[i].strip().strip("|").split("|")]
    cols = [j for j, h in enumerate(heads) if h.startswith(quote.column)]
    if len(cols) != 1 or cols[0] >= len(cells):
        raise FigureError(f"{quote.file}:{header + 1}: no single column {quote.column!r} for {quote.what!r} "
                          f"(columns: {', '.join(heads)})")
    m = re.search(NUMBER, cells[cols[0]].replace("**", "").replace("`", ""))
    if m is None:
        raise FigureError(f"{quote.file}:{i + 1}: no number in the {quote.column!r} cell for {quote.what!r}")
    return Located(quote, i + 1, m.group("v"))


def half_unit(text: str) -> float:
    """Half a unit of the last digit written: "471" 0.5, "0.95" 0.005, "3.3e-3" 0.5e-4."""
    mantissa, _, exponent = text.lower().partition("e")
    decimals = len(mantissa.partition(".")[2])
    return 0.5 * 10.0 ** (int(exponent or 0) - decimals)


def fmt(value: float, text: str) -> str:
    """The measurement to two more digits than the text quotes."""
    if "e" in text.lower():
        mantissa = text.lower().partition("e")[0]
        return f"{value:.{len(mantissa.partition('.')[2]) + 2}e}"
    return f"{value:.{len(text.partition('.')[2]) + 2}f}"


def compare(loc: Located, value: float) -> str:
    if loc.quote.timing:
        return "timing"
    quoted = float(loc.text)
    return "ok" if abs(value - quoted) <= half_unit(loc.text) * (1 + 1e-9) + 1e-12 else "STALE"


# ---------------------------------------------------------------------------------------------


def parse_benches(items: list[str]) -> dict[str, Path]:
    benches = {}
    for item in items:
        label, sep, folder = item.partition("=")
        if not sep or label not in SOURCES or not label.startswith("uncertain"):
            names = ", ".join(k for k in SOURCES if k.startswith("uncertain"))
            raise FigureError(f"--bench {item!r}: expected LABEL=DIR with LABEL one of {names}")
        if not (Path(folder) / "bench.csv").is_file():
            raise FigureError(f"--bench {item!r}: {folder}/bench.csv does not exist")
        benches[label] = Path(folder)
    return benches


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    tier = parser.add_mutually_exclusive_group()
    tier.add_argument("--quick", action="store_true", help="only the bus loads and the plans of the k table")
    tier.add_argument("--full", action="store_true", help="also the 40-world benches")
    parser.add_argument("--bench", action="append", default=[], metavar="LABEL=DIR",
                        help="read a bench's bench.csv from DIR instead of running it (labels: uncertain_0, "
                             "uncertain_2, uncertain_mpc_0, uncertain_mpc_2, uncertain_rl_2, uncertain_residual_2, "
                             "uncertain_residual_told_2)")
    parser.add_argument("--only", default=None, metavar="SOURCES",
                        help="comma-separated measurements to run, whatever the tier (e.g. mpc,busload_0.4)")
    parser.add_argument("--root", type=Path, default=ROOT, help="where README.md and docs/ are (default: the repo)")
    parser.add_argument("--keep", type=Path, default=None, help="keep the measurements' outputs in this folder")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    args = parser.parse_args(argv)
    try:
        return run(args)
    except FigureError as e:
        print(f"readme_figures: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("readme_figures: interrupted", file=sys.stderr)
        return 130


def run(args) -> int:
    from tqdm import tqdm

    level = TIERS.index("quick" if args.quick else "full" if args.full else "default")
    benches = parse_benches(args.bench)
    only = None if args.only is None else [name.strip() for name in args.only.split(",") if name.strip()]
    unknown = [name for name in only or () if name not in SOURCES]
    if unknown or only == []:
        raise FigureError(f"--only {args.only!r}: expected names among {', '.join(SOURCES)}")
    texts: dict[str, str] = {}
    for name in sorted({q.file for q in QUOTES}):
        try:
            texts[name] = (args.root / name).read_text(encoding="utf-8")
        except OSError as e:
            raise FigureError(f"{args.root / name}: {e.strerror or e}") from None
    located = [locate(q, texts[q.file]) for q in QUOTES]  # every anchor checked before anything runs
    if only is not None:
        chosen = [loc for loc in located if loc.quote.source in only]
    else:
        chosen = [loc for loc in located
                  if TIERS.index(SOURCES[loc.quote.source].tier) <= level or loc.quote.source in benches]
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="readme_figures_") as tmp:
        scratch = args.keep or Path(tmp)
        scratch.mkdir(parents=True, exist_ok=True)
        ctx = Context(scratch, benches)
        names = list(dict.fromkeys(loc.quote.source for loc in chosen))
        source_s: dict[str, float] = {}
        with tqdm(names, desc="measuring", unit="source", file=sys.stderr, disable=args.no_progress) as bar:
            for name in bar:
                bar.set_postfix_str(SOURCES[name].label)
                t = time.perf_counter()
                try:
                    ctx.get(name)
                except MeasureError:
                    pass
                source_s[name] = time.perf_counter() - t
    records, stale, unmeasured = [], [], []
    for loc in chosen:
        try:
            value = float(loc.quote.pick(ctx.get(loc.quote.source)))
            status, shown = compare(loc, value), fmt(value, loc.text)
        except MeasureError as e:
            value, status, shown = math.nan, f"unmeasured: {e}", "-"
        except (KeyError, IndexError, TypeError, ValueError, ZeroDivisionError) as e:
            value, status, shown = math.nan, f"unmeasured: {type(e).__name__} {e}", "-"
        print(f"{loc.where:<22} {loc.quote.what:<58} quoted {loc.text:>9}  measured {shown:>11}  {status}")
        rec = {"where": loc.where, "what": loc.quote.what, "quoted": loc.text,
               "measured": None if math.isnan(value) else value, "status": status.split(":")[0]}
        records.append(rec)
        if status == "STALE":
            stale.append(f"{loc.where} {loc.quote.what}: quoted {loc.text}, measured {shown}")
        elif status.startswith("unmeasured"):
            unmeasured.append(f"{loc.where} {loc.quote.what}: {status}")
    skipped = len(located) - len(chosen)
    for line in stale:
        print(f"readme_figures: stale: {line}", file=sys.stderr)
    for line in unmeasured:
        print(f"readme_figures: {line}", file=sys.stderr)
    print(f"{len(chosen)} figures checked, {len(stale)} stale, {len(unmeasured)} unmeasured, {skipped} not measured "
          f"in this mode (see --full, --bench, --only); {time.perf_counter() - t0:.0f} s")
    print(json.dumps({"tier": TIERS[level], "checked": len(chosen), "stale": len(stale),
                      "unmeasured": len(unmeasured), "skipped": skipped,
                      "source_s": {k: round(v, 2) for k, v in source_s.items()}, "figures": records}))
    return 1 if stale or unmeasured else 0


if __name__ == "__main__":
    sys.exit(main())
