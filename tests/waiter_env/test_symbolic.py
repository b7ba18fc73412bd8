"""The CasADi model equals the Pinocchio/scipy one it is generated from."""
import casadi as ca
import numpy as np
import pytest

from planners.identification.base_parameters import find_base_parameters
from planners.ocp import OcpOptions, WaiterOcp
from planners.ocp.nlp import compile_functions
from waiter_env.robot.symbolic import SymbolicPath, SymbolicRobot, arm_joints, level_joint_motion


def _random_states(model, rng, n):
    q = rng.uniform(model.q_min_rad, model.q_max_rad, size=(n, 6))
    qd = rng.normal(size=(n, 6)) * 0.5 * model.qd_max_rad_s
    qdd = rng.normal(size=(n, 6)) * 20.0
    return q, qd, qdd


def _dynamics_function(robot: SymbolicRobot) -> ca.Function:
    q, qd, qdd = (ca.SX.sym(n, 6) for n in ("q", "qd", "qdd"))
    tau, cups, R = robot.dynamics_and_cups(q, qd, qdd)
    return ca.Function("dyn", [q, qd, qdd], [robot.rigid_body_torque(q, qd, qdd), tau, cups, R])


def _check_rnea(model, robot, rng):
    f = _dynamics_function(robot)
    for q, qd, qdd in zip(*_random_states(model, rng, 25)):
        rb, tau, _, _ = (np.array(v) for v in f(q, qd, qdd))
        np.testing.assert_allclose(rb.ravel(), model.rigid_body_torque(q, qd, qdd), rtol=0, atol=1e-9)
        np.testing.assert_allclose(tau.ravel(), model.inverse_dynamics(q, qd, qdd), rtol=0, atol=1e-9)


def test_rnea_equals_pinocchio_nominal(model, rng):
    _check_rnea(model, SymbolicRobot(model), rng)


def test_rnea_equals_pinocchio_identified_parameters(model, rng):
    """Base parameters of a perturbed arm mapped to a standard vector: same torques, symbolic and pin."""
    pi = model.standard_parameters()
    truth = pi * (1.0 + 0.2 * rng.uniform(-1, 1, size=pi.shape))
    base = find_base_parameters(model, n_samples=300, seed=1)
    pi_eq = base.standard_equivalent(base.from_standard(truth), anchor=pi)
    identified = model.with_parameters(pi_eq)
    _check_rnea(identified, SymbolicRobot(identified), rng)
    # the base-equivalent vector has the perturbed arm's torques, and differs from the nominal's
    f = _dynamics_function(SymbolicRobot(identified))
    q, qd, qdd = (a[0] for a in _random_states(model, rng, 1))
    tau = np.array(f(q, qd, qdd)[1]).ravel()
    np.testing.assert_allclose(tau, model.with_parameters(truth).inverse_dynamics(q, qd, qdd), atol=1e-8)
    assert np.abs(tau - model.inverse_dynamics(q, qd, qdd)).max() > 1e-3


def test_explicit_parameters_need_no_pinocchio_inertia(model, rng):
    """A linear-parameter vector with a massless body (not representable as pin.Inertia) still works."""
    pi = model.standard_parameters()
    pi[0] = 0.0  # body 1 mass: unidentifiable, zero in a base-parameter vector
    f = _dynamics_function(SymbolicRobot(model, parameters=pi))
    for q, qd, qdd in zip(*_random_states(model, rng, 5)):
        expected = model.regressor(q, qd, qdd) @ pi
        np.testing.assert_allclose(np.array(f(q, qd, qdd)[1]).ravel(), expected, atol=1e-9)


def test_cup_forces_and_tray_rotation(model, rng):
    f = _dynamics_function(SymbolicRobot(model))
    for q, qd, qdd in zip(*_random_states(model, rng, 10)):
        _, _, cups, R = (np.array(v) for v in f(q, qd, qdd))
        np.testing.assert_allclose(cups.T, model.cup_specific_forces(q, qd, qdd), atol=1e-10)
        np.testing.assert_allclose(R, model.tray_pose(q)[0], atol=1e-12)


def test_symbolic_path_equals_scipy(scenario, rng):
    path = scenario.wrist_path()
    sp = SymbolicPath(path)
    s = ca.SX.sym("s")
    f = ca.Function("r", [s], [sp.derivative(s, k) for k in range(4)])
    for sv in np.concatenate([[0.0, 1.0], rng.uniform(0, 1, 8)]):
        out = [np.array(v).ravel() for v in f(sv)]
        ref = [path.position(sv), path.tangent(sv), path.curvature_vector(sv), path.third_derivative(sv)]
        for a, b in zip(out, ref):
            np.testing.assert_allclose(a, b, atol=1e-12)


def test_symbolic_path_multi_span(rng):
    """A path with several knot spans (more control points than degree + 1) is piecewise right."""
    from waiter_env.robot.path import WristPath

    path = WristPath(rng.uniform(-1, 1, size=(8, 3)), degree=3)
    sp = SymbolicPath(path)
    s = ca.SX.sym("s")
    f = ca.Function("r", [s], [sp.derivative(s, 0), sp.derivative(s, 2)])
    for sv in rng.uniform(0, 1, 20):
        np.testing.assert_allclose(np.array(f(sv)[0]).ravel(), path.position(sv), atol=1e-12)
        np.testing.assert_allclose(np.array(f(sv)[1]).ravel(), path.curvature_vector(sv), atol=1e-10)


def test_arm_ik_and_level_wrist(scenario, model, rng):
    path = scenario.wrist_path()
    sp = SymbolicPath(path)
    robot = SymbolicRobot(model)
    s, sd, sdd = ca.SX.sym("s"), ca.SX.sym("sd"), ca.SX.sym("sdd")
    near = model.level_tray_wrist(model.ik_wrist(path.position(0.0)))
    arm = ca.Function("arm", [s, sd, sdd], list(arm_joints(model, sp, s, sd, sdd)))
    level = ca.Function("lvl", [s, sd, sdd], list(level_joint_motion(model, robot, sp, s, sd, sdd, near)))
    for sv, sdv, sddv in zip(rng.uniform(0, 1, 6), rng.uniform(0, 2, 6), rng.uniform(-5, 5, 6)):
        r, rd, rdd = path.kinematics(sv, sdv, sddv)
        expected = model.ik_wrist(r, rd, rdd)
        for a, b in zip(arm(sv, sdv, sddv), expected):
            np.testing.assert_allclose(np.array(a).ravel(), b, atol=1e-10)
        q = np.array(level(sv, sdv, sddv)[0]).ravel()
        np.testing.assert_allclose(q[3:], model.level_tray_wrist(expected[0]), atol=1e-10)
        # the level wrist rates are the time derivative of the level wrist angles (central difference)
        h = 1e-6
        qp = np.array(level(sv + h * sdv, 0, 0)[0]).ravel()
        qm = np.array(level(sv - h * sdv, 0, 0)[0]).ravel()
        np.testing.assert_allclose(np.array(level(sv, sdv, sddv)[1]).ravel()[3:], (qp - qm)[3:] / (2 * h), atol=1e-6)


@pytest.fixture(scope="module")
def small_ocp(scenario, model):
    return WaiterOcp(scenario, model, OcpOptions(n_intervals=4, progress=False, compile=False))


def test_hand_assembled_derivatives_equal_casadi_ad(small_ocp, rng):
    """The block-diagonal Jacobian and Hessian equal CasADi's own AD of the NLP."""
    nlp = small_ocp.nlp
    w, p = nlp.nlp["x"], nlp.nlp["p"]
    lam_f, lam_g = ca.MX.sym("lf"), ca.MX.sym("lg", nlp.n_g)
    auto_jac = ca.Function("aj", [w, p], [ca.jacobian(nlp.nlp["g"], w)])
    auto_hess = ca.Function("ah", [w, p, lam_f, lam_g],
                            [ca.triu(ca.hessian(lam_f * nlp.nlp["f"] + ca.dot(lam_g, nlp.nlp["g"]), w)[0])])
    T, X = 2.0, np.zeros((12, 5))
    X[0] = np.linspace(0, 1, 5)
    X[1:4] = small_ocp.wrist_start[:, None] + 0.1 * rng.normal(size=(3, 5))
    X[4:] = rng.normal(size=(8, 5))
    wv = nlp.pack(T, X, rng.normal(size=(4, 4)) * 50)
    pv, lv = small_ocp.parameters(np.full(4, 0.3)), rng.normal(size=nlp.n_g)
    J = np.array(ca.densify(nlp.derivatives["jac_g"](wv, pv)[1]))
    np.testing.assert_allclose(J, np.array(ca.densify(auto_jac(wv, pv))), atol=1e-9)
    H = np.array(ca.densify(nlp.derivatives["hess_lag"](wv, pv, 0.7, lv)))
    np.testing.assert_allclose(H, np.array(ca.densify(auto_hess(wv, pv, 0.7, lv))), atol=1e-8)


def test_compiled_node_functions_equal_virtual_machine(small_ocp, rng, tmp_path):
    nlp = small_ocp.nlp
    compiled = compile_functions([nlp.g_node, nlp.jac_node], cache_dir=tmp_path)
    if compiled is None:
        pytest.skip("no C compiler")
    xs = np.r_[0.4, small_ocp.wrist_start, rng.normal(size=4) * 0.2, rng.normal(size=4) * 0.1]
    p = small_ocp.parameters(np.full(4, 0.3))
    for vm, cc in zip([nlp.g_node, nlp.jac_node], compiled):
        np.testing.assert_allclose(np.array(ca.densify(cc(xs, p))), np.array(ca.densify(vm(xs, p))), atol=1e-12)


def test_compiled_code_is_kept_and_loaded_again(small_ocp, rng, tmp_path, monkeypatch):
    """The second compile of the same functions loads the kept libraries (no cc runs); other code
    (another robot constant) gets libraries of its own."""
    import subprocess

    nlp = small_ocp.nlp
    if compile_functions([nlp.g_node], cache_dir=tmp_path) is None:
        pytest.skip("no C compiler")
    kept = sorted(p.name for p in tmp_path.glob("*.so"))
    assert len(kept) == 1 and not list(tmp_path.glob(".*.tmp"))  # no partial library is left behind

    def no_cc(*args, **kwargs):
        raise AssertionError(f"cc ran again: {args[0]}")

    with monkeypatch.context() as m:
        m.setattr(subprocess, "Popen", no_cc)
        again = compile_functions([nlp.g_node], cache_dir=tmp_path)
    xs = np.r_[0.4, small_ocp.wrist_start, rng.normal(size=8) * 0.1]
    p = small_ocp.parameters(np.full(4, 0.3))
    np.testing.assert_allclose(np.array(again[0](xs, p)), np.array(nlp.g_node(xs, p)), atol=1e-12)
    x = ca.SX.sym("x")
    other = [ca.Function("g_node", [x], [2.5 * x])]
    assert compile_functions(other, cache_dir=tmp_path) is not None
    assert len(list(tmp_path.glob("g_node_*.so"))) == 2


def test_one_transcription_serves_every_cup_layout_and_payload(scenario, rng):
    """Cup points, payload and mu are parameters: an OCP for shifted, heavier cups reuses the
    nominal one's transcription, and its rows are the torques and cones of those cups' robot."""
    from planners.ocp import G_CONE_SCALE
    from planners.ocp.nlp import TranscriptionCache
    from waiter_env.control import with_cup_payload

    pos = np.asarray(scenario.cups.positions_m, float).copy()
    pos[:, :2] += rng.uniform(-0.01, 0.01, (len(pos), 2))
    other = scenario.replace(cups__positions_m=pos, cups__mass_kg=1.4 * scenario.cups.mass_kg, cups__mu=0.3)
    options = OcpOptions(n_intervals=4, progress=False, compile=False)
    cache = TranscriptionCache()
    models = [with_cup_payload(s.robot_model(), s.cups) for s in (scenario, other)]
    ocps = [WaiterOcp(s, m, options, cache) for s, m in zip((scenario, other), models)]
    assert cache.built == 1 and ocps[0].nlp is ocps[1].nlp
    ocp, cone = ocps[1], np.full(4, 0.3)
    xs = np.r_[0.4, ocp.wrist_start, rng.normal(size=4) * 0.2, rng.normal(size=4) * 0.1]
    g = np.array(ocp.nlp.g_node(xs, ocp.parameters(cone))).ravel()
    q, qd, qdd = ocp.motion_function(ocp.nlp.full_state(xs))
    qs = [ca.SX.sym(n, 6) for n in ("q", "qd", "qdd")]
    robot = SymbolicRobot(models[1])  # the robot of the shifted, heavier cups, its constants folded in
    dyn = ca.Function("dyn", qs, list(robot.dynamics_and_cups(*qs, options.coulomb_smoothing_rad_s)[:2]))
    tau, cups = (np.array(v) for v in dyn(q, qd, qdd))
    tau = tau.ravel()
    np.testing.assert_allclose(g[ocp.node_rows["torque"]], tau / (ocp.margin * scenario.limits.tau_max_nm),
                               atol=1e-12)
    eps = options.cone_smoothing_m_s2
    cones = (np.sqrt(cups[0] ** 2 + cups[1] ** 2 + eps**2) - cone * cups[2]) / G_CONE_SCALE
    np.testing.assert_allclose(g[ocp.node_rows["non_slip"]], cones, atol=1e-12)
    nominal = np.array(ocps[0].nlp.g_node(xs, ocps[0].parameters(cone))).ravel()
    assert np.abs(g - nominal)[ocp.node_rows["torque"]].max() > 1e-3  # the heavier cups load the arm
