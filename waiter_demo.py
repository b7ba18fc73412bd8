"""`waiter demo`: the whole paper on the default scenario, into one run folder.

identify -> plan on the identified model -> execute in the plant -> replay through the HIL
harness -> compare with TOPP-RA (inside the plan) -> report.md, plots and an animated GIF.
Each stage is the subcommand a user would run, with the same outputs. The run folder is built as
``logs/<timestamp>.partial`` and renamed to ``logs/<timestamp>`` only when complete, so no run
overwrites another and an interrupted one never looks whole. The stages run inside the run folder
and are given paths relative to it, so every path they save in their JSON files or print is
relative to the run folder and still right after the rename.
"""
from __future__ import annotations

import contextlib
import json
import shutil
from collections.abc import Callable
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path

import numpy as np
from tqdm import tqdm

from waiter_env.atomic import atomic_path
from waiter_env.errors import WaiterError

PAPER = {"t_e_s": 1.35, "tilt_deg": 75.0, "v_max_m_s": 6.2, "a_max_m_s2": 27.0}
K_JERK_TIME_OPTIMAL = 1e-7  # a second plan with a 100x lighter jerk weight than the paper's k


class StageError(WaiterError):
    """A demo stage was given bad input (its own one-line message was printed above)."""


@dataclass(frozen=True)
class DemoSettings:
    """Extra options per stage; ``QUICK`` trades accuracy for a run of a few minutes."""

    identify: tuple[str, ...] = ()
    plan: tuple[str, ...] = ()
    gif_every_steps: int = 4  # env control steps (10 ms) between GIF frames: 25 frames per s, played in real time
    gif_size: tuple[int, int] = (560, 420)


FULL = DemoSettings()
QUICK = DemoSettings(identify=("--periods", "1", "--quiet"),
                     plan=("--intervals", "120", "--no-level-check"),
                     gif_every_steps=8, gif_size=(320, 240))


def run_demo(out_dir: str | Path = "logs", quick: bool = False, scenario: str | None = None,
             truth_seed: int | None = None, *, cli: Callable[[list[str]], int]) -> tuple[Path, int]:
    """Run every stage into a new ``out_dir/<timestamp>``; returns (folder, exit code).

    ``cli`` runs one stage's command line and returns its exit code (``waiter_cli.main``).
    ``truth_seed`` makes the plant a seeded random true robot (``--truth-seed``) in every stage.
    """
    if truth_seed is not None and truth_seed < 0:
        raise StageError(f"--truth-seed must be >= 0, got {truth_seed}")
    settings = QUICK if quick else FULL
    final = _new_run_dir(Path(out_dir).resolve())
    work = final.with_name(final.name + ".partial")
    work.mkdir(parents=True)
    scenario = None if scenario is None else str(Path(scenario).resolve())  # the stages run in `work`
    print(f"waiter demo: run folder {final}; the stages' paths are relative to it")
    try:
        with contextlib.chdir(work):
            code = _stages(work, settings, scenario, truth_seed, cli)
    except BaseException:
        shutil.rmtree(work, ignore_errors=True)
        raise
    work.rename(final)
    print(f"report: {final / 'report.md'}")
    return final, code


def _stages(d: Path, s: DemoSettings, scenario: str | None, truth_seed: int | None,
            cli: Callable[[list[str]], int]) -> int:
    """The stages, run with the working directory ``d`` and paths relative to it."""
    scen = ["--scenario", scenario] if scenario else []
    truth = ["--truth-seed", str(truth_seed)] if truth_seed is not None else []
    ident = Path("identification") / "identified.json"
    plan = Path("plan") / "plan.npz"
    stages = [
        ("identify", ["identify", "--out", str(ident.parent), *scen, *truth, *s.identify]),
        ("plan", ["plan", "--model", str(ident), "--out", str(plan.parent), *scen, *s.plan]),
        ("plan, light jerk weight", ["plan", "--model", str(ident), "--out", "plan_light_k",
                                     "--k-jerk", str(K_JERK_TIME_OPTIMAL), "--no-level-check",
                                     *scen, *s.plan]),
        ("run", ["run", str(plan), "--model", str(ident), "--compare", "--out", "run", *scen, *truth]),
        ("hil", ["hil", "replay", str(plan), "--feedforward", "identified", "--model", str(ident),
                 "--compare-run", "run", "--out", "hil", *scen, *truth]),
    ]
    failed = []
    bar = tqdm(stages, desc="waiter demo", unit="stage", position=0)
    for name, argv in bar:
        bar.set_postfix_str(name)
        code = cli(argv)
        if code == 2:
            raise StageError(f"stage {name!r} stopped on bad input (see the message above)")
        if code:
            failed.append(name)
    bar.set_postfix_str("gif")
    make_gif(d / plan, d / ident, d / "waiter.gif", s)
    figures = collect_figures(d)
    with atomic_path(d / "report.md") as tmp:
        tmp.write_text(report_markdown(figures, failed, s is QUICK))
    return 1 if failed else 0


def _new_run_dir(logs: Path) -> Path:
    stamp = datetime.now(timezone.utc).strftime("%Y%m%dT%H%M%SZ")
    path, k = logs / stamp, 1
    while path.exists() or path.with_name(path.name + ".partial").exists():
        path, k = logs / f"{stamp}-{k}", k + 1
    return path


def make_gif(plan_path: Path, identified: Path, out: Path, s: DemoSettings) -> list[int]:
    """Animated GIF of the robot carrying the cups (``waiter_env.run.gif``): the plan played in
    WaiterEnv with the identified feed-forward, a camera that follows the tray, the clock and the
    wrist path drawn, in real time. Returns the frame durations in ms."""
    from waiter_env.run.gif import GifConfig, make_plan_gif
    from waiter_env.trajectory import Trajectory

    config = GifConfig(size=s.gif_size, every_steps=s.gif_every_steps)
    return make_plan_gif(Trajectory.load(plan_path), out, config, feedforward="identified",
                         identified_path=identified, progress=True)


PLOT_SECTIONS = {  # top folder (itself, else its prefix) or "compare": report heading, in report order
    "identification": "Identification (Sect. 2.1)", "plan": "Plan (Sect. 3)",
    "plan_light_k": f"Plan with a lighter jerk weight, k = {K_JERK_TIME_OPTIMAL:g} (`plan_light_k`)",
    "run": "Execution in the plant (Figs. 12-13)", "compare": "Feed-forward compared (Fig. 13)",
    "hil": "HIL replay through the CAN / CiA 402 harness",
}
SECTION_NOTES = {  # section: a paragraph under its heading
    "plan_light_k": "The same path and model with a 100x lighter jerk term in eq. (23): joint 1's torque and "
                    "velocity now both reach their limits, the picture of the paper's Figs. 4 and 5.",
    "hil": "The plan streamed over the virtual CAN bus to six emulated CiA 402 drives (`waiter hil replay "
           "--compare-run run`), in lock-step with the plant.",
}
PLOT_CAPTIONS = {  # file stem: caption, in report order within a folder; {kind} is the run's feed-forward
    "identification": "Fig. 2: measured, identified and nominal-model torques on the verification run, "
                      "with the residuals measured minus identified and measured minus nominal",
    "identification_residuals": "Fig. 2, residuals: measured minus identified torque, each joint on its own scale",
    "plan_velocities": "Fig. 4: joint velocities over their limits",
    "plan_torques": "Fig. 5: planned motor torques over their limits",
    "plan_cups": "Figs. 6-9: the cups' tangential acceleration against the friction limit",
    "plan_path_wrist": "Fig. 10: path parameter and wrist angles",
    "plan_tilt": "tilt of the tray and the cups' speed and acceleration",
    "run_torques": "Fig. 12, {kind}: applied and feed-forward motor torques, and the PD share",
    "run_tracking_error": "Fig. 13, {kind}: joint tracking errors",
    "run_slip": "cup slip on the tray, {kind}",
    "compare_tracking_error": "Fig. 13 compared: |tracking error| per joint with identified feed-forward, "
                              "nominal feed-forward and PD alone (log scale)",
    "hil_tracking": "tracking error per joint through the CAN bus and the CiA 402 drives, against the same "
                    "plan executed directly in the plant (dashed)",
    "hil_drive_states": "CiA 402 state of each drive over time, decoded from the statusword of every bus cycle, "
                        "with the drives' state changes and faults",
}
RUN_KINDS = {"identified": "identified feed-forward", "nominal": "nominal feed-forward", "none": "PD alone"}


def find_plots(d: Path, main_kind: str | None = None) -> list[tuple[str, str, str]]:
    """Every PNG under the run folder ``d`` as (section, path relative to d, caption), in report
    order; ``main_kind`` is the feed-forward of the run written to ``d/run`` itself."""
    rels = [p.relative_to(d) for p in d.rglob("*.png")]
    rels = [r for r in rels if not any(part.startswith(".") for part in r.parts)]  # atomic writes in flight
    return [(_plot_section(r), r.as_posix(), _plot_caption(r, main_kind)) for r in sorted(rels, key=_plot_key)]


def _plot_section(rel: Path) -> str:
    if rel.stem.startswith("compare"):
        return "compare"
    folder = rel.parts[0] if len(rel.parts) > 1 else ""
    if folder in PLOT_SECTIONS:
        return folder
    return next((s for s in PLOT_SECTIONS if folder.startswith(s)), "other")


def _plot_key(rel: Path) -> tuple:
    sections, stems = list(PLOT_SECTIONS), list(PLOT_CAPTIONS)
    section = _plot_section(rel)
    return (sections.index(section) if section in sections else len(sections), rel.parent.as_posix(),
            stems.index(rel.stem) if rel.stem in stems else len(stems), rel.name)


def _plot_caption(rel: Path, main_kind: str | None) -> str:
    if rel.parts[0] == "run":
        kind = rel.parts[1] if len(rel.parts) > 2 else main_kind or "run"
    else:
        kind = rel.parent.as_posix()
    text = PLOT_CAPTIONS.get(rel.stem, rel.stem.replace("_", " "))
    if rel.parts[0] == "plan_light_k":
        text = f"lighter jerk weight k = {K_JERK_TIME_OPTIMAL:g}, {text}"
    return text.replace("{kind}", RUN_KINDS.get(kind, kind))


def collect_figures(d: Path) -> dict:
    """The headline figures of a run folder, read from the stages' JSON files."""
    load = lambda p: json.loads(p.read_text()) if p.is_file() else {}
    ident, plan = load(d / "identification" / "identified.json"), load(d / "plan" / "plan.json")
    run, hil = load(d / "run" / "run.json"), load(d / "hil" / "hil.json")
    light = load(d / "plan_light_k" / "plan.json")
    compare = load(d / "run" / "compare.json")
    level = plan.get("level_tray", {})
    return {
        "t_e_s": plan.get("t_e"), "tilt_deg": plan.get("tilt_max_deg"),
        "v_max_m_s": plan.get("cup_v_max_m_s"), "a_max_m_s2": plan.get("cup_a_max_m_s2"),
        "active_fraction": plan.get("active_fraction"), "solver": plan.get("solver", {}),
        "constraint_ratio": plan.get("constraint_ratio", {}),
        "light_k": {"t_e_s": light.get("t_e"), "tilt_deg": light.get("tilt_max_deg"),
                    "torque_ratio": light.get("constraint_ratio", {}).get("torque_per_joint", [None])[0],
                    "k": light.get("scenario", {}).get("ocp", {}).get("k_jerk")},
        "torque_ratio_j1": (plan.get("constraint_ratio", {}).get("torque_per_joint") or [None])[0],
        "toppra_t_e_s": level.get("toppra_t_e"), "level_ocp_t_e_s": level.get("ocp_t_e"),
        "ident_rel_rms": ident.get("verification", {}).get("rel_rms_error"),
        "ident_rel_rms_nominal": ident.get("verification", {}).get("rel_rms_error_nominal"),
        "n_base": ident.get("n_base"),
        "sim_slip_m": _max(run.get("max_cup_slip_m")), "sim_track_rad": _max(run.get("max_tracking_error_rad")),
        "hil_slip_m": _max(hil.get("max_cup_slip_m")), "hil_track_rad": _max(hil.get("max_tracking_error_rad")),
        "hil_faults": len(hil.get("drive_faults", [])) if hil else None,
        "bus_load": hil.get("bus", {}).get("load", {}),
        "compare": compare,
        "plots": find_plots(d, run.get("feedforward")),
        "truth": run.get("truth") or ident.get("truth") or {},
        "base_param_error": ident.get("verification", {}).get("base_param_error", {}),
        "excitation_source": ident.get("excitation", {}).get("source", {}),
        "plan_on_true_robot": run.get("plan_on_true_robot", {}),
    }


def _max(values):
    return None if not values else float(np.max(values))


def report_markdown(f: dict, failed: list[str], quick: bool) -> str:
    """report.md: the headline table of paper against ours, then the details and the plots."""
    fmt = lambda v, spec: "n/a" if v is None else format(v, spec)
    ident_max = _max(f["ident_rel_rms"])
    light = f["light_k"]
    rows = [
        ("t_e (s), k = 1e-5 as in the paper", PAPER["t_e_s"], fmt(f["t_e_s"], ".3f")),
        (f"t_e (s), k = {fmt(light['k'], 'g')}", "-", fmt(light["t_e_s"], ".3f")),
        ("joint 1 torque / 90 % limit, k = 1e-5 and the lighter k", "at the limit",
         f"{fmt(f['torque_ratio_j1'], '.2f')} and {fmt(light['torque_ratio'], '.2f')}"),
        ("largest tilt of the tray normal (deg)", PAPER["tilt_deg"], fmt(f["tilt_deg"], ".1f")),
        ("cups' v_max (m/s)", PAPER["v_max_m_s"], fmt(f["v_max_m_s"], ".2f")),
        ("cups' a_max (m/s^2)", PAPER["a_max_m_s2"], fmt(f["a_max_m_s2"], ".1f")),
        ("identification: worst RMS torque error / Q_max", "\"excellent matching\" (Fig. 2)",
         fmt(None if ident_max is None else 100 * ident_max, ".2f") + " %"),
        ("cup slip in simulation (mm)", "none (experiment)", fmt(None if f["sim_slip_m"] is None else 1e3 * f["sim_slip_m"], ".3f")),
        ("cup slip through HIL (mm)", "none (experiment)", fmt(None if f["hil_slip_m"] is None else 1e3 * f["hil_slip_m"], ".3f")),
    ]
    lines = ["# waiter demo report", ""]
    if quick:
        lines += ["*Quick run (`waiter demo --quick`): one measured identification period, 120 shooting "
                  "intervals, no level-tray OCP. The full run is `waiter demo`.*", ""]
    if failed:
        lines += [f"**Stages whose checks failed: {', '.join(failed)}** (their outputs are kept).", ""]
    lines += ["| | paper | ours |", "|---|---|---|"]
    lines += [f"| {name} | {paper} | {ours} |" for name, paper, ours in rows]
    lines += _truth_markdown(f)
    lines += ["", "## Time gained by tilting", "",
              f"- TOPP-RA with the tray held level: t_e = {fmt(f['toppra_t_e_s'], '.3f')} s"
              + (f"; our OCP with the tilt held level: {fmt(f['level_ocp_t_e_s'], '.3f')} s" if f["level_ocp_t_e_s"] else ""),
              f"- time-optimal with tilt: t_e = {fmt(f['t_e_s'], '.3f')} s",
              f"- a torque, velocity or non-slip constraint within 5 % of its limit for "
              f"{fmt(None if f['active_fraction'] is None else 100 * f['active_fraction'], '.0f')} % of the motion",
              f"- solver: {f['solver'].get('name', 'n/a')}, {f['solver'].get('status', 'n/a')}, "
              f"{f['solver'].get('iterations', 'n/a')} iterations",
              "", "Constraint ratios on the dense 400 us grid (against the 90 % planning limits):", ""]
    lines += [f"- {k}: {v:.4f}" for k, v in f["constraint_ratio"].items() if isinstance(v, (int, float))]
    lines += ["", "## Execution", "", "| feed-forward | max tracking error (rad) | max cup slip (mm) | saturated steps |",
              "|---|---|---|---|"]
    for kind, v in f["compare"].items():
        lines.append(f"| {kind} | {_max(v['max_tracking_error_rad']):.2e} | {1e3 * _max(v['max_cup_slip_m']):.3f} | "
                     f"{v['saturated_steps']} |")
    lines += ["", "## Where we differ from the paper", "",
              "- **t_e.** With the paper's k = 1e-5 the jerk term of eq. (23) weighs heavily on our arm "
              "(built from public figures, not the real RX130L's unpublished data): joint 1's velocity and "
              "the cups' friction bind, its torque does not. With a lighter k the solution is nearly "
              "time-optimal in the paper's sense, joint 1's torque and velocity both near their limits, "
              "and t_e comes out close to the paper's 1.35 s."]
    lines += ["", f"HIL (lock-step, CiA 402 drives on a virtual CAN bus): max tracking error "
              f"{fmt(f['hil_track_rad'], '.2e')} rad, drive faults: {f['hil_faults']}.", "",
              "## Plots", "", "![robot carrying the cups](waiter.gif)", ""]
    lines += _plots_markdown(f["plots"])
    return "\n".join(lines) + "\n"


def _truth_markdown(f: dict) -> list[str]:
    """What robot the plant simulated, and how the identification and the plan fared on it."""
    truth, bp = f["truth"], f["base_param_error"]
    if not truth:
        return []
    spec = truth.get("spec", {})
    masses = ", ".join(f"{m:.2f}" for m in spec.get("mass_factors", []))
    fric = ", ".join(f"{a:.1f}/{b:.1f}" for a, b in zip(spec.get("viscous_factors", []), spec.get("coulomb_factors", [])))
    source = f["excitation_source"]
    how = ("loaded from the stored result " + str(source.get("asset", "")) + " (the same SLSQP result, "
           "`waiter identify --optimize-excitation` re-optimizes)") if source.get("kind") == "stored" else \
        "optimized in this run (SLSQP)"
    lines = ["", "## The robot the plant simulated", "",
             f"- The plant is the true robot (`plant.urdf` in each stage's folder), not the nominal model: "
             f"{'the nominal robot' if truth.get('nominal') else truth.get('source', '')}. Link masses x ({masses}); "
             f"friction viscous/Coulomb x ({fric}); tray payload {spec.get('payload_mass_kg', 0):.2f} kg. "
             "The planner, the controllers and the identification never see it.",
             "- Identification against it: RMS torque error / Q_max identified "
             + " ".join(f"{100 * e:.2f}" for e in f["ident_rel_rms"] or []) + " %, nominal model "
             + " ".join(f"{100 * e:.2f}" for e in f["ident_rel_rms_nominal"] or []) + " %.",
             f"- Base parameters: the {len(bp.get('significant', []))} that carry >= 1 % of a joint's Q_max are within "
             f"{100 * bp.get('max_abs_rel_error_significant', float('nan')):.1f} % of the truth's.",
             f"- Excitation: {how}."]
    true = f["plan_on_true_robot"]
    if true:
        lines.append("- The plan on the true robot with its cups: torque / Q_max "
                     + " ".join(f"{r:.2f}" for r in true["max_torque_ratio"])
                     + (" (within Table 3)" if true["within_limits"] else " (**beyond Table 3**)") + ".")
    return lines


def _plots_markdown(plots: list[tuple[str, str, str]]) -> list[str]:
    """Markdown lines embedding each (section, path, caption) of ``find_plots``, under section headings."""
    lines, section = [], None
    for sec, path, caption in plots:
        if sec != section:
            section = sec
            lines += [f"### {PLOT_SECTIONS.get(sec, 'Other plots')}", ""]
            lines += [SECTION_NOTES[sec], ""] if sec in SECTION_NOTES else []
        lines += [f"![{caption}]({path})", "", f"*{caption}* (`{path}`)", ""]
    return lines
