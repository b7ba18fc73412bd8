"""The bench's tables and files: per-method and per-family rows, bench.md (with what each
method knew), bench.csv, bench.json and bench.png."""
from __future__ import annotations

import csv
import io
from dataclasses import asdict
from pathlib import Path

import numpy as np

from waiter_env.atomic import atomic_path, write_json
from waiter_env.figures import new_figure, save_png

from .config import BenchConfig


def aggregate(eps: list, method: str, family: str) -> dict:
    """The table row of ``eps``: success rate, t_e mean/min over successes, worst slip and ratio, mean
    energy, the largest stick ratio against the full mu, and ``friction_overrun_rate``, the share of
    episodes whose stick ratio went above 1 (more friction asked than the full mu gives)."""
    ok = [e.t_e_s for e in eps if e.success]
    finite = lambda xs: [x for x in xs if np.isfinite(x)]
    slips, ratios, energies, sticks = (finite([getattr(e, a) for e in eps])
                                       for a in ("max_slip_m", "max_ratio", "energy_nm2s", "max_stick_ratio"))
    overruns = [bool(e.friction_overrun) for e in eps if e.friction_overrun is not None]
    replans = [e.replan for e in eps if e.replan]
    return {"method": method, "family": family, "episodes": len(eps),
            "success_rate": len(ok) / len(eps) if eps else float("nan"),
            "t_e_mean_s": float(np.mean(ok)) if ok else float("nan"),
            "t_e_min_s": float(np.min(ok)) if ok else float("nan"),
            "max_slip_mm": 1e3 * max(slips) if slips else float("nan"),
            "max_constraint_ratio": max(ratios) if ratios else float("nan"),
            "friction_overrun_rate": float(np.mean(overruns)) if overruns else float("nan"),
            "energy_mean_nm2s": float(np.mean(energies)) if energies else float("nan"),
            "max_stick_ratio": max(sticks) if sticks else float("nan"), **_replan_columns(replans)}


def _replan_columns(replans: list) -> dict:
    """An online re-planner's timing over the episodes (NaN and 0 for the methods that plan once)."""
    nan = float("nan")
    return {"replan_period_s": replans[0]["period_s"] if replans else nan,
            "replan_p50_s_median": float(np.median([r["solve_p50_s"] for r in replans])) if replans else nan,
            "replan_p99_s_max": max(r["solve_p99_s"] for r in replans) if replans else nan,
            "replan_max_s": max(r["solve_max_s"] for r in replans) if replans else nan,
            "replans": sum(r["replans"] for r in replans), "replans_late": sum(r["late"] for r in replans),
            "replans_failed": sum(r["failed"] for r in replans),
            "replans_unfinished": sum(r.get("unfinished", 0) for r in replans),
            "episodes_p99_at_period": sum(r["solve_p99_s"] >= r["period_s"] for r in replans)}


COLUMNS = (("method", "method", "{}"), ("episodes", "episodes", "{}"), ("success_rate", "success", "{:.0%}"),
           ("t_e_mean_s", "mean t_e (s)", "{:.3f}"), ("t_e_min_s", "min t_e (s)", "{:.3f}"),
           ("max_slip_mm", "max slip (mm)", "{:.2f}"), ("max_constraint_ratio", "max constraint ratio", "{:.3f}"),
           ("friction_overrun_rate", "friction overrun", "{:.0%}"),
           ("energy_mean_nm2s", "energy ∫τ² (N²m²s)", "{:.3g}"),
           ("max_stick_ratio", "max stick ratio (full mu)", "{:.3f}"))


KNEW = {  # what each method is told, beside what the env observes (docs/env.md)
    "planner": "the known scenario's nominal cups (mu, points, mass, fill), open loop",
    "planner-robust": "the known scenario and its [uncertainty] ranges, open loop",
    "oracle": "the cups' true mu, points, mass and fill, open loop",
    "toppra": "the known scenario at the low end of its mu range, open loop",
    "mpc": "the known scenario and its ranges, then what the env observes: it re-plans from the measured state",
    "rl": "the known scenario's level path, nominal model and mu, then what the env observes (the path "
          "state, each cup's slip since the start)",
    "rl-reference": "rl's interface alone (its action held at zero: the rest-to-rest clock and the tilt rule), "
                    "open loop",
    "rl-residual": "what the env observes, on TOPP-RA's reference at the known mu; the policy trained where "
                   "mu and the cups are told, on the uncertain family the one trained there (or --residual-policy)",
    "rl-residual-reference": "rl-residual's reference alone (its action held at zero), open loop",
    "naive": "the nominal scenario, open loop",
}
FAMILY_KNOWN = {"paper": "the paper's scenario as it is (the plant runs its [truth] robot)",
                "randomized": "the draw's mu and cup points exactly, not its robot or cup mass",
                "uncertain": "the nominal scenario and its ranges; the cups' truth and the robot are hidden"}


def _knowledge(config: BenchConfig) -> list[str]:
    """The markdown lines saying what each family's methods knew and what each method was told."""
    lines = ["", "What the methods knew. No method is told the true robot."]
    lines += [f"- family `{f}`: {FAMILY_KNOWN[f]}" for f in config.families]
    lines += [f"- `{m}`: {KNEW[m]}" for m in config.methods]
    return lines


def _table(rows: list) -> str:
    head = "| " + " | ".join(c[1] for c in COLUMNS) + " |"
    sep = "|" + "|".join("---" for _ in COLUMNS) + "|"
    body = ["| " + " | ".join("-" if isinstance(r[k], float) and not np.isfinite(r[k]) else f.format(r[k])
                              for k, _, f in COLUMNS) + " |" for r in rows]
    return "\n".join([head, sep, *body])


def markdown(rows, family_rows, config: BenchConfig, meta: dict) -> str:
    fams = ", ".join(config.families)
    parts = [f"## Benchmark: {config.episodes} episodes per method and family ({fams}), seed {config.seed}",
             "", "All scenarios:", "", _table(rows)]
    for f in config.families:
        parts += ["", f"Family `{f}`:", "", _table([r for r in family_rows if r["family"] == f])]
    parts += _knowledge(config)
    parts += [f"\n`{r['method']}` re-planned every {1e3 * r['replan_period_s']:.0f} ms: {r['replans']} re-plans, "
              f"solve time median p50 {1e3 * r['replan_p50_s_median']:.0f} ms, worst episode's p99 "
              f"{1e3 * r['replan_p99_s_max']:.0f} ms, max {1e3 * r['replan_max_s']:.0f} ms; {r['replans_late']} late, "
              f"{r['replans_failed']} failed, {r['replans_unfinished']} cut short by the iteration budget (not "
              f"played); p99 at or above the period in {r['episodes_p99_at_period']} episodes."
              for r in rows if r["replans"]]
    parts += ["", "t_e: time to rest at s = 1 (successful episodes only). "
                  + ("" if meta["naive_duration_s"] is None else
                     f"Naive motion: {meta['naive_duration_s']:.2f} s smooth cruise. ")
                  + f"Wall time {meta['wall_s']:.0f} s"
                  f"{_executor_note(meta['executor'])}."]
    return "\n".join(parts)


def _executor_note(executor: dict) -> str:
    if executor["executor"] != "ray":
        return ""
    retried = f", {executor['retries']} episode(s) retried after a worker died" if executor["retries"] else ""
    return f" on Ray ({executor['cluster_cpus']:g} CPUs{retried})"


def write_report(out: Path, episodes, rows, family_rows, md: str, meta: dict, variants) -> dict:
    files = {"csv": out / "bench.csv", "family_csv": out / "bench_families.csv", "md": out / "bench.md",
             "json": out / "bench.json", "png": out / "bench.png"}
    for key, data in (("csv", rows), ("family_csv", family_rows)):
        buf = io.StringIO()
        writer = csv.DictWriter(buf, fieldnames=list(data[0]))
        writer.writeheader()
        writer.writerows(data)
        with atomic_path(files[key]) as tmp:
            tmp.write_text(buf.getvalue())
    with atomic_path(files["md"]) as tmp:
        tmp.write_text(md + "\n")
    write_json(files["json"], {**meta, "rows": rows, "family_rows": family_rows,
                               "episodes": [asdict(e) for e in episodes], "variants": [asdict(v) for v in variants]})
    plot_bench(family_rows, files["png"])
    return files


def plot_bench(family_rows: list, path: Path) -> None:
    """Bars per method and family: success rate, mean t_e, worst slip, mean energy (PNG; drawn on
    its own Agg canvas, matplotlib's global backend is left alone)."""
    methods = list(dict.fromkeys(r["method"] for r in family_rows))
    families = list(dict.fromkeys(r["family"] for r in family_rows))
    panels = (("success_rate", "success rate"), ("t_e_mean_s", "mean t_e (s)"),
              ("max_slip_mm", "max cup slip (mm)"), ("energy_mean_nm2s", "mean ∫τ² dt (N²m²s)"))
    fig = new_figure((14, 4.3), constrained=False)
    axes = fig.subplots(1, len(panels))
    width = 0.8 / len(families)
    x = np.arange(len(methods))
    for ax, (key, label) in zip(axes, panels):
        for i, fam in enumerate(families):
            vals = [next(r[key] for r in family_rows if r["method"] == m and r["family"] == fam) for m in methods]
            ax.bar(x + (i - (len(families) - 1) / 2) * width, np.nan_to_num(vals, nan=0.0), width, label=fam)
        ax.set_xticks(x, methods, rotation=30, ha="right", fontsize=8)
        ax.set_title(label)
        ax.grid(True, axis="y", alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    save_png(fig, path)
