"""The online re-planner: it keeps the cups on a world whose mu is 20 % below the nominal one, where
the open-loop plan slides them; each new motion joins the old one without a jump; an episode
repeats exactly; bad settings are one line."""
import numpy as np
import pytest

from planners.mpc import MpcConfig, MpcError, MpcPolicy
from planners.ocp import OcpOptions, plan
from waiter_env.env.policies import PlannedTrajectoryPolicy
from waiter_env.env.waiter import WaiterEnv


def play(world, policy, options=None):
    """One episode of ``policy`` in WaiterEnv on ``world``: (info at the end, actions, max slip m)."""
    env = WaiterEnv(world)
    try:
        obs, info = env.reset(seed=0, options=options)
        actions, slip, done = [], 0.0, False
        while not done:
            actions.append(policy.act(obs))
            obs, _, term, trunc, info = env.step(actions[-1])
            slip = max(slip, float(np.max(info["cup_slip_m"])))
            done = term or trunc
    finally:
        env.close()
    return info, np.array(actions), slip


@pytest.fixture(scope="module")
def slick(scenario):
    """The paper's scenario whose cups' true mu is 0.272, 20 % below the 0.34 everybody is told."""
    return scenario.with_cup_truth(mu=0.8 * scenario.cups.mu)


@pytest.fixture(scope="module")
def mpc_run(scenario, slick):
    policy = MpcPolicy(scenario, 0.01)
    joins = []
    replan = policy._replan

    def recording(t_switch):
        before = [policy._target(t) for t in (t_switch - 0.01, t_switch)]  # what the drives would follow
        replan(t_switch)
        if policy.segments[-1].t0_s == t_switch:
            joins.append((before, [policy._target(t) for t in (t_switch - 0.01, t_switch)]))

    policy._replan = recording
    info, actions, slip = play(slick, policy)
    return policy, info, actions, slip, joins


def test_mpc_keeps_the_cups_where_the_open_loop_plan_slides_them(scenario, slick, mpc_run):
    traj = plan(scenario, options=OcpOptions(progress=False, level_check=False))
    open_loop = PlannedTrajectoryPolicy(traj, 0.01, scenario)
    _, _, open_slip = play(slick, open_loop, open_loop.reset_options())
    policy, info, _, slip, _ = mpc_run
    assert open_slip > 1e-3 and slip < 1e-3 and info["is_success"]
    stats = policy.replan_stats()
    assert stats["belief"]["slipped_cup"] is not None  # it learned mu from the first slip
    assert stats["belief"]["held"] <= slick.true_cups().mu * 1.05 < scenario.cups.mu
    assert stats["replans"] > 20 and stats["failed"] == 0


def test_each_new_motion_joins_the_old_one_without_a_jump(mpc_run):
    joins = mpc_run[4]
    assert len(joins) > 20
    for old, new in joins:  # position, velocity and acceleration of p = (s, q4, q5, q6)
        assert np.allclose(old, new, atol=1e-9)  # the motion before t_switch is untouched, and at t_switch it joins


def test_an_mpc_episode_repeats_exactly(scenario, slick, mpc_run):
    """The policy acts on simulated time and a fixed iteration budget, not the wall clock."""
    _, actions, _ = play(slick, MpcPolicy(scenario, 0.01))
    assert np.array_equal(actions, mpc_run[2])


def test_a_replan_its_budget_cuts_short_is_never_played(scenario, slick):
    """Two IPOPT iterations per re-plan leave many re-plans unfinished: the motion in force goes on,
    the next re-plan carries on from the iterate, and the cups still stay put."""
    policy = MpcPolicy(scenario, 0.01, MpcConfig(max_iter=2))
    info, _, slip = play(slick, policy)
    stats = policy.replan_stats()
    assert stats["unfinished"] >= stats["replans"] // 3 and stats["failed"] == 0
    assert info["is_success"] and slip < 1e-3
    assert 0 < len(policy.log.played_violations) and max(policy.log.played_violations) <= MpcConfig().accept_violation


@pytest.mark.parametrize("kwargs, match", [({"period_s": 0.0}, "MpcConfig.period_s"),
                                           ({"n_intervals": 1}, "MpcConfig.n_intervals"),
                                           ({"slip_threshold_m": -1.0}, "MpcConfig.slip_threshold_m"),
                                           ({"back_off_step": 0.0}, "MpcConfig.back_off_step"),
                                           ({"cone_tightening": 1.5}, "MpcConfig.cone_tightening")])
def test_bad_mpc_settings_are_one_line(kwargs, match):
    with pytest.raises(MpcError, match=match):
        MpcConfig(**kwargs)


def test_a_period_off_the_control_grid_is_refused(scenario):
    with pytest.raises(MpcError, match=r"period_s = 0.045 s must be a multiple of the control step 0.01 s"):
        MpcPolicy(scenario, 0.01, MpcConfig(period_s=0.045))
