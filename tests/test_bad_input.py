"""Issue 13, items 4 and 5: bad input is one line and exit 2, infeasible limits are refused early,
a planning wall-time limit ends with exit 1, and Ctrl-C or a kill leave no temporary files."""
import copy
import os
import re
import signal
import subprocess
import sys
import textwrap
import time

import pytest
import tomli_w
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from planners.ocp import OcpOptions, PlanningError, PlanningTimeout, plan
from waiter_env.atomic import STALE_PART_S, atomic_path, write_json
from waiter_env.errors import WaiterError
from waiter_env.scenario import PAPER_SCENARIO, Scenario, load_scenario
from support import PAPER_RAW, assert_one_line, cli, own_lines

# joint 2 holds the arm at the start (472 N m of 477 allowed) but not halfway (494 N m at s = 0.5)
HALFWAY_INFEASIBLE_TAU_MAX_NM = [1126.0, 530.0, 849.0, 264.0, 615.0, 189.0]


def scenario_file(tmp_path, section: str, key: str, value) -> str:
    raw = copy.deepcopy(PAPER_RAW)
    raw[section][key] = value
    path = tmp_path / "bad.toml"
    path.write_text(tomli_w.dumps(raw))
    return str(path)


# --- item 5: the scenario loader ------------------------------------------------------------------
@pytest.mark.parametrize("section, key, value, fragments", [
    ("cups", "mu", True, ["cups.mu must be a number", "true", "a boolean"]),
    ("cups", "mu", "0.34", ["cups.mu must be a number", "'0.34'", "a string"]),
    ("cups", "mass_kg", 1e300, ["cups.mass_kg = 1e+300 kg is out of range"]),
    ("ocp", "n_intervals", 1e9, ["ocp.n_intervals must be an integer, got 1000000000.0"]),
    ("ocp", "n_intervals", 10**9, ["ocp.n_intervals = 1000000000 is out of range", "[2, 5000]"]),
    ("ocp", "n_intervals", 2**63 - 1, ["ocp.n_intervals = 9223372036854775807 is out of range"]),
    ("plant", "dt_s", 1e-12, ["plant.dt_s = 1e-12 s is out of range"]),
    ("plant", "gravity_m_s2", 1e200, ["plant.gravity_m_s2 = 1e+200 m/s^2 is out of range"]),
    ("path", "degree", 0, ["path.degree must be >= 1", "got 0"]),
    ("limits", "tau_max_nm", [1126.0, 1126.0, 849.0, 264.0, 615.0, False], ["limits.tau_max_nm", "false"]),
], ids=lambda v: v if isinstance(v, str) else None)
def test_bad_scenario_value_is_one_line(tmp_path, capfd, section, key, value, fragments):
    code, lines = cli(capfd, "scenario", scenario_file(tmp_path, section, key, value))
    assert_one_line(code, lines, *fragments)


def test_boolean_and_string_are_not_numbers():
    for value in (True, "0.34"):
        raw = copy.deepcopy(PAPER_RAW)
        raw["cups"]["mu"] = value
        with pytest.raises(WaiterError, match="cups.mu must be a number"):
            Scenario.from_dict(raw)


@pytest.mark.parametrize("content", [bytes(range(256)) * 4, "# café\n".encode("latin-1")], ids=["binary", "latin-1"])
def test_scenario_file_that_is_not_utf8(tmp_path, capfd, content):
    path = tmp_path / "scenario.toml"
    path.write_bytes(content + PAPER_SCENARIO.read_bytes())
    code, lines = cli(capfd, "scenario", path)
    assert_one_line(code, lines, "not UTF-8 text", str(path))


def test_urdf_that_is_not_xml(tmp_path, capfd):
    hostname = "/etc/hostname" if os.path.isfile("/etc/hostname") else tmp_path / "hostname"
    if not os.path.isfile(hostname):
        hostname.write_text("myhost\n")
    code, lines = cli(capfd, "scenario", scenario_file(tmp_path, "robot", "urdf", str(hostname)))
    assert_one_line(code, lines, f"robot.urdf = '{hostname}'", "not a URDF")


def test_urdf_without_a_tray_link(tmp_path, capfd):
    urdf = tmp_path / "no_tray.urdf"
    text = (PAPER_SCENARIO.parent.parent / "assets" / "rx130l.urdf").read_text()
    urdf.write_text(text.replace('"tray"', '"platter"'))
    code, lines = cli(capfd, "scenario", scenario_file(tmp_path, "robot", "urdf", str(urdf)))
    assert_one_line(code, lines, "robot.urdf", "no link named 'tray'")


# --- item 5: the command line --------------------------------------------------------------------
def test_out_naming_a_file(tmp_path, capfd):
    afile = tmp_path / "afile"
    afile.write_text("keep me\n")
    code, lines = cli(capfd, "plan", "--out", afile)
    assert_one_line(code, lines, "is a file, not a folder", str(afile))
    code, lines = cli(capfd, "hold", "--out", afile / "hold")
    assert_one_line(code, lines, "is a file, not a folder")
    assert afile.read_text() == "keep me\n"


def test_nan_and_inf_options(capfd):
    for argv in (("hold", "--seconds", "nan"), ("plan", "--mu", "inf"), ("plan", "--max-wall-s", "inf")):
        code, lines = cli(capfd, *argv)
        assert_one_line(code, lines, f"argument {argv[1]}: must be a finite number", repr(argv[2]))


def test_bad_flag_is_one_line_in_a_fresh_process(tmp_path):
    for argv in (("plan", "--bogus"), ("hold", "--seconds", "nan"), ("run",)):
        result = subprocess.run([sys.executable, "-m", "waiter_cli", *argv], capture_output=True, text=True,
                                cwd=tmp_path)
        lines = own_lines(result.stderr)
        assert result.returncode == 2 and len(lines) == 1, result.stderr
        assert lines[0].startswith("waiter") and ": error: " in lines[0] and "Traceback" not in result.stderr


def toml_values():
    numbers = st.one_of(st.integers(-2**63, 2**63 - 1), st.floats(allow_nan=True, allow_infinity=True))
    leaves = st.one_of(numbers, st.booleans(), st.text(max_size=12), st.datetimes())
    lists = st.lists(st.one_of(numbers, st.lists(numbers, max_size=4)), max_size=7)
    return st.one_of(leaves, lists, st.dictionaries(st.text(max_size=5), numbers, max_size=2))


FIELDS = [(section, key) for section, part in Scenario.from_dict(PAPER_RAW).to_dict().items() for key in part]


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_loader_never_raises_anything_but_a_scenario_error(tmp_path, data):
    path = tmp_path / "random.toml"
    if data.draw(st.booleans(), label="bytes"):
        path.write_bytes(data.draw(st.binary(max_size=400), label="content"))
    else:
        raw = copy.deepcopy(PAPER_RAW)
        for _ in range(data.draw(st.integers(1, 3), label="edits")):
            section, key = data.draw(st.sampled_from(FIELDS), label="field")
            raw.setdefault(section, {})[key] = data.draw(toml_values(), label="value")
        path.write_text(tomli_w.dumps(raw))
    try:
        assert isinstance(load_scenario(path), Scenario)
    except WaiterError as exc:
        assert "\n" not in str(exc)


# --- item 4: infeasibility found early, no plan grinds ----------------------------------------------
def halfway_infeasible():
    return load_scenario().replace(limits__tau_max_nm=HALFWAY_INFEASIBLE_TAU_MAX_NM)


def test_limit_infeasible_halfway_is_refused_in_seconds():
    scenario = halfway_infeasible()
    start = time.perf_counter()
    with pytest.raises(PlanningError) as info:
        plan(scenario, options=OcpOptions(progress=False))
    assert time.perf_counter() - start <= 5.0
    message = str(info.value)
    assert "\n" not in message and "s = 0.500" in message and "joint 2" in message, message
    assert "477.0 N m" in message and "best tray attitude" in message


def test_limit_infeasible_halfway_from_the_cli(tmp_path, capfd):
    path = scenario_file(tmp_path, "limits", "tau_max_nm", HALFWAY_INFEASIBLE_TAU_MAX_NM)
    code, lines = cli(capfd, "plan", "--scenario", path, "--out", tmp_path / "plan")
    assert_one_line(code, lines, "infeasible limits", "s = 0.500", "joint 2")
    assert not (tmp_path / "plan").exists()


def test_wall_time_limit_ends_planning_with_exit_1(tmp_path, capfd):
    with pytest.raises(PlanningTimeout, match="wall-time limit max_wall_s = 0.01 s"):
        plan(load_scenario(), options=OcpOptions(progress=False, level_check=False, max_wall_s=0.01))
    code, lines = cli(capfd, "plan", "--max-wall-s", "2", "--no-plots", "--out", tmp_path / "plan")
    assert_one_line(code, lines, "wall-time limit max_wall_s = 2 s", exit_code=1)
    assert not (tmp_path / "plan" / "plan.npz").exists()


def test_a_plan_that_fails_while_its_figures_are_drawn_leaves_nothing(tmp_path, capfd, monkeypatch):
    """The figures are drawn alongside the level-tray check; when that check runs out of time, the
    figures of the motion that was never written are removed, and so is the folder."""
    import planners.ocp.planning as ocp

    def out_of_time(*args, **kwargs):
        time.sleep(1.0)  # the figures are being drawn meanwhile
        raise PlanningTimeout("planning hit its wall-time limit max_wall_s = 1 s")

    monkeypatch.setattr(ocp, "level_check", out_of_time)
    code, lines = cli(capfd, "plan", "--intervals", "60", "--out", tmp_path / "plan")
    assert_one_line(code, lines, "wall-time limit", exit_code=1)
    assert not (tmp_path / "plan").exists()


def test_tilting_plan_where_the_level_tray_is_infeasible():
    """At 522 N m allowed the arm is held level everywhere, but not with joint 2's Coulomb friction on
    top: TOPP-RA fails, the tilting OCP plans, and the level-tray check is skipped, not ground on."""
    scenario = load_scenario().replace(limits__tau_max_nm=[1126.0, 580.0, 849.0, 264.0, 615.0, 189.0])
    traj = plan(scenario, options=OcpOptions(progress=False, n_intervals=100))
    assert traj.meta["solver"]["success"]
    assert traj.meta["level_tray"]["ocp_status"] == "not run: TOPP-RA found no level-tray motion"


@pytest.mark.slow
def test_ipopt_iterations_stay_cheap_near_infeasibility():
    """Without the early check IPOPT wanders on the halfway-infeasible case; before the cap on its
    inertia correction (OcpOptions.max_hessian_perturbation) iterations 80-100 took 30-78 s each."""
    from planners.ocp import WaiterOcp
    from waiter_env.control import with_cup_payload

    scenario = halfway_infeasible()
    model = with_cup_payload(scenario.robot_model(), scenario.cups)
    ocp = WaiterOcp(scenario, model, OcpOptions(progress=False, max_iter=150))
    report = ocp.solve(None, ocp.initial_guess(None))
    assert not report.success and report.wall_s / report.iterations < 0.5, report


# --- item 5: no temporary files left behind -------------------------------------------------------
def test_interrupt_removes_the_temporary_file(tmp_path):
    with pytest.raises(KeyboardInterrupt):
        with atomic_path(tmp_path / "plan.json") as tmp:
            tmp.write_text("half")
            raise KeyboardInterrupt
    assert list(tmp_path.iterdir()) == []


def test_stale_temporary_files_of_a_killed_run_are_removed(tmp_path):
    stale, fresh = tmp_path / ".plan.json.k1ll3d.part.json", tmp_path / ".plan.json.l1v3w.part.json"
    other = tmp_path / ".run.json.k1ll3d.part.json"
    for path in (stale, fresh, other):
        path.write_text("{")
    old = time.time() - STALE_PART_S - 5
    os.utime(stale, (old, old))
    os.utime(other, (old, old))
    write_json(tmp_path / "plan.json", {"ok": True})
    assert not stale.exists() and fresh.exists() and other.exists()  # a young one may be a live writer's
    assert (tmp_path / "plan.json").read_text().strip().endswith("}")


def test_atomic_path_fsyncs_before_the_rename(tmp_path, monkeypatch):
    import waiter_env.atomic as atomic

    calls = []
    real_fsync, real_replace = os.fsync, os.replace
    monkeypatch.setattr(atomic.os, "fsync", lambda fd: (calls.append("fsync"), real_fsync(fd))[1])
    monkeypatch.setattr(atomic.os, "replace", lambda a, b: (calls.append("replace"), real_replace(a, b))[1])
    write_json(tmp_path / "x.json", [1])
    assert calls == ["fsync", "replace", "fsync"]  # the file, the rename, the folder


def test_ctrl_c_during_plan_is_one_line_and_leaves_nothing(tmp_path):
    out = tmp_path / "plan"
    proc = subprocess.Popen([sys.executable, "-m", "waiter_cli", "plan", "--out", str(out)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    time.sleep(2.0)
    proc.send_signal(signal.SIGINT)
    _, stderr = proc.communicate(timeout=120)
    lines = own_lines(stderr)
    assert proc.returncode == 130 and len(lines) == 1 and "interrupted" in lines[0], stderr
    leftovers = [p.name for p in out.rglob("*")] if out.exists() else []
    assert not any(".part" in name or name == "plan.npz" for name in leftovers), leftovers


def test_a_ctrl_c_that_casadi_swallows_while_the_ocp_is_built_still_interrupts(monkeypatch):
    """CasADi's ``vertcat`` wraps a test in a bare ``except: pass``: a Ctrl-C whose KeyboardInterrupt
    is raised there was lost and ``waiter plan`` ran to the end (exit 0, a plan written). The
    build notes the signal, so the KeyboardInterrupt still ends it."""
    import casadi as ca

    from planners.ocp import WaiterOcp

    original, rang = ca.vertcat, []

    def vertcat_swallowing_a_ctrl_c(*args):
        if not rang:
            rang.append(True)
            try:  # as casadi.vertcat does
                signal.raise_signal(signal.SIGINT)
            except:  # noqa: E722
                pass
        return original(*args)

    monkeypatch.setattr(ca, "vertcat", vertcat_swallowing_a_ctrl_c)
    with pytest.raises(KeyboardInterrupt):
        WaiterOcp(load_scenario(), options=OcpOptions(progress=False, compile=False))
    assert rang and signal.getsignal(signal.SIGINT) is signal.default_int_handler


@pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")  # the hook's, as Python reports it
def test_a_ctrl_c_during_a_fork_still_interrupts():
    """``waiter plan`` forks its checks and plots beside the solve. A Ctrl-C that lands during a
    fork raises its KeyboardInterrupt in the fork's at-fork hooks, which only report it
    ("Exception ignored in: <function _releaseLock>"): the plan ran to the end and exited 0 (a
    fresh clone's run of test_ctrl_c_during_plan_is_one_line_and_leaves_nothing). The fork notes
    the signal, so the KeyboardInterrupt still ends it."""
    from planners.ocp.alongside import ForkedCall, can_fork

    if not can_fork():
        pytest.skip("ForkedCall forks on Linux only")
    armed = [True]

    def ring_in_the_hook():  # stays registered for the process: rings once
        if armed:
            armed.clear()
            signal.raise_signal(signal.SIGINT)

    os.register_at_fork(after_in_parent=ring_in_the_hook)
    with pytest.raises(KeyboardInterrupt):
        ForkedCall(os.getpid)
    assert not armed and signal.getsignal(signal.SIGINT) is signal.default_int_handler


def test_ctrl_c_while_importing_is_one_line(tmp_path):
    """SIGINT once numpy is imported (-X importtime reports each import): the packages load inside main."""
    proc = subprocess.Popen([sys.executable, "-X", "importtime", "-m", "waiter_cli", "scenario"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, cwd=tmp_path)
    seen = []
    for line in proc.stderr:
        seen.append(line)
        if re.search(r"\|\s+numpy$", line.rstrip()):
            proc.send_signal(signal.SIGINT)
            break
    _, rest = proc.communicate(timeout=60)
    lines = [ln for ln in own_lines("".join(seen) + rest) if not ln.startswith("import time:")]
    assert proc.returncode == 130 and len(lines) == 1 and "interrupted" in lines[0], lines


def ctrl_c_as_swig_reports_it():
    """A Ctrl-C that lands while SWIG checks a CasADi call's arguments: its KeyboardInterrupt
    becomes the overload error (a fresh run of ``waiter plan`` interrupted during TOPP-RA's
    baseline printed this traceback and exited 1)."""
    try:
        signal.raise_signal(signal.SIGINT)
    except KeyboardInterrupt:
        raise NotImplementedError("Wrong number or type of arguments for function 'Function_call'.") from None


def test_noting_blocks_nest_and_each_ends_as_interrupted():
    """An inner block raises KeyboardInterrupt at its own end for a Ctrl-C a bare ``except``
    swallowed; the outer one, whose caller went on, still ends as interrupted."""
    from waiter_env.interrupts import noting_interrupts

    went_on = []
    with pytest.raises(KeyboardInterrupt):
        with noting_interrupts() as outer:
            with pytest.raises(KeyboardInterrupt):
                with noting_interrupts() as inner:
                    assert not inner
                    try:  # as casadi.vertcat does
                        signal.raise_signal(signal.SIGINT)
                    except:  # noqa: E722
                        pass
                    went_on.append(bool(inner))
            went_on.append(bool(outer))
    assert went_on == [True, True] and signal.getsignal(signal.SIGINT) is signal.default_int_handler


def test_a_ctrl_c_that_a_library_turns_into_its_own_error_is_an_interrupt():
    from waiter_env.interrupts import noting_interrupts

    with pytest.raises(KeyboardInterrupt):
        with noting_interrupts():
            ctrl_c_as_swig_reports_it()
    with pytest.raises(NotImplementedError):  # without a Ctrl-C the error is the error
        with noting_interrupts():
            raise NotImplementedError("Wrong number or type of arguments")


def test_a_ctrl_c_inside_plan_that_ends_in_an_error_ends_plan_as_interrupted(monkeypatch):
    """``plan`` is one block: a Ctrl-C swallowed in TOPP-RA's baseline, after which planning
    failed, is a KeyboardInterrupt, not the failure."""
    import planners.ocp.planning as planning
    from planners.ocp.feasibility import HoldViolation
    from planners.toppra_baseline import BaselineError

    def baseline_swallowing_a_ctrl_c(*args, **kwargs):
        try:
            signal.raise_signal(signal.SIGINT)
        except:  # noqa: E722
            pass
        raise BaselineError("TOPP-RA found no parameterization")

    monkeypatch.setattr(planning, "plan_level_tray", baseline_swallowing_a_ctrl_c)
    monkeypatch.setattr(planning, "holding_violation", lambda *a: HoldViolation(0.5, 2, 494.0, 477.0, 530.0, 0.9))
    with pytest.raises(KeyboardInterrupt):
        plan(load_scenario(), options=OcpOptions(progress=False, compile=False))


@pytest.mark.parametrize("raise_it", ["swig", "waiter_error"])
def test_waiter_reports_a_ctrl_c_a_library_turned_into_an_error_as_one_interrupted_line(
        raise_it, monkeypatch, capfd, tmp_path):
    """``waiter`` runs each command in a noting block: a Ctrl-C that came back as SWIG's overload
    error (a traceback before) or as one of waiter's own errors (a wrong error line before) is exit
    130 and the one "interrupted" line."""
    import planners.ocp.cli as plan_cli
    from planners.ocp.alongside import ChildError

    def first_step(out):
        if raise_it == "swig":
            ctrl_c_as_swig_reports_it()
        try:
            signal.raise_signal(signal.SIGINT)
        except KeyboardInterrupt:
            raise ChildError("baseline_checks in its child process ended with exit code 1") from None

    monkeypatch.setattr(plan_cli, "check_output_folder", first_step)
    code, lines = cli(capfd, "plan", "--out", str(tmp_path / "plan"))
    assert code == 130 and lines == ["waiter plan: interrupted; no partial output was left behind"], lines
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler


def test_a_ctrl_c_raised_in_code_run_from_a_string_still_exits_130(tmp_path):
    """dataclasses and namedtuple build their methods with ``exec`` of a string. A Ctrl-C that
    landed there left CPython's mark of an unhandled Ctrl-C set, and ``python -m`` (not a script,
    which exits at once) checks it: after the one "interrupted" line, the process killed itself
    by SIGINT (exit -2, in 7 of 36 ``waiter plan`` runs interrupted 1.55 to 1.77 s in, strace
    showing its own ``kill(pid, SIGINT)``)."""
    (tmp_path / "ctrl_c_in_exec.py").write_text(textwrap.dedent("""
        import signal, sys
        import waiter_cli, waiter_env.cli as commands
        def load_scenario(*args):
            exec("signal.raise_signal(signal.SIGINT)")  # as a dataclass being built
        commands.load_scenario = load_scenario
        sys.exit(waiter_cli.main(["scenario"]))
    """))
    proc = subprocess.run([sys.executable, "-m", "ctrl_c_in_exec"], capture_output=True, text=True, timeout=120,
                          cwd=tmp_path)
    assert proc.returncode == 130, (proc.returncode, proc.stderr)
    assert own_lines(proc.stderr) == ["waiter scenario: interrupted; no partial output was left behind"]
