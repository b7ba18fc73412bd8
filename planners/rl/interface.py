"""What the RL interfaces that act through a controller share (the residual's and the path's): one
WaiterEnv in jerk mode whose world changes per episode, a pool of known worlds with their
precomputed geometry, and the training reward.

The agent's action goes to a controller (``command(action, raw_obs)`` -> WaiterEnv's normalized
jerk, ``observation(raw_obs)`` -> the agent's observation, ``reset()``), built per episode from the
world's precomputed object (``_build``: a ``ResidualReference`` or a ``LevelGeometry``).
"""
from __future__ import annotations

import gymnasium as gym
import numpy as np

from waiter_env.scenario import PAPER_SCENARIO, load_scenario

FAMILIES = ("paper", "randomized", "uncertain")


def shaped_reward(cfg, ds: float, dt: float, slip_increase_m: np.ndarray, stick: np.ndarray, success: bool,
                  failed: bool) -> float:
    """r = progress ds - time_cost dt - slip_per_mm sum_i (slip_i increase / 1 mm)
    - stick_weight sum_i max(0, min(stick_i, 3) - stick_soft) + success_bonus [success]
    - failure_penalty [failure] (the fields of ``cfg``)."""
    return (cfg.progress * ds - cfg.time_cost_per_s * dt
            - cfg.slip_per_mm * float(np.maximum(slip_increase_m, 0.0).sum()) / 1e-3
            - cfg.stick_weight * float(np.maximum(np.minimum(stick, 3.0) - cfg.stick_soft, 0.0).sum())
            + cfg.success_bonus * success - cfg.failure_penalty * failed)


class ControllerEnv(gym.Env):
    """The base of the controller interfaces over WaiterEnv's worlds (module docstring).

    One WaiterEnv (``"waiter_env:waiter_env/Waiter-v0"``, jerk mode) whose world changes per
    episode through ``reset(options={"world": ...})``, drawn from a generator of its own seeded
    from the reset's seed, so the worlds are not the bench's. The families:
      paper: the scenario's own world ([truth]); with probability ``cfg.paper_probability`` when
        other families are in, which share the rest equally;
      randomized: a draw of WaiterEnv's domain randomization (``RandomizeConfig``, the bench's
        randomized family: mu and the cup points told to the controller). A pool of
        ``cfg.world_pool`` of them is kept and refreshed (``cfg.new_world_probability``), since a
        world's precomputed object takes a while;
      uncertain: the bench's uncertain family, a fresh draw every episode: the cups' truth (mu,
        mass, points, fill) from the scenario's ``[uncertainty]`` and a random true robot, in the
        bench's order (``draw_variants``). The controller is built from the nominal scenario,
        the belief, exactly as the bench's ``rl-residual`` row builds it (its reference is
        TOPP-RA's for the nominal mu, not ``lowest_mu``), so it is the paper's object; the truth
        reaches the plant alone (``World.cup_truth``).

    Subclasses give ``_build(known)`` (the world's object), ``_controller(obj)`` and
    ``_reset_options(obj)``, and set ``cfg`` before calling ``__init__``.
    """

    metadata = {"render_modes": ["rgb_array"]}

    def __init__(self, scenario: str | None, families: tuple[str, ...], render_mode: str | None, obs_size: int):
        from waiter_env.env.randomization import RandomizeConfig
        from waiter_env.env.waiter import EnvConfig

        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"unknown render_mode {render_mode!r} (known: rgb_array)")
        self.render_mode = render_mode
        unknown = sorted(set(families) - set(FAMILIES))
        if unknown or not families:
            raise ValueError(f"unknown world family {unknown[0] if unknown else '(none)'!r} "
                             f"(known: {', '.join(FAMILIES)})")
        self.families = tuple(families)
        scenario = str(scenario or PAPER_SCENARIO)
        self.nominal = load_scenario(scenario)
        if "uncertain" in self.families and self.nominal.uncertainty.is_empty:
            raise ValueError(f"world family 'uncertain' needs an [uncertainty] section in {scenario}")
        self.env = gym.make("waiter_env:waiter_env/Waiter-v0", scenario=scenario, action_mode="jerk",
                            render_mode=render_mode, config=EnvConfig(max_episode_s=self.cfg.max_steps * 0.01),
                            max_episode_steps=-1)  # it truncates itself at max_steps
        self.dt = self.env.unwrapped.control_dt_s
        self.randomize = RandomizeConfig()
        self._paper = None
        self._pool: list = []  # (World, the world's object)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (3,), np.float32)
        self.observation_space = gym.spaces.Box(-20.0, 20.0, (obs_size,), np.float32)
        self.controller = None
        self._world_rng = None

    def _world(self):
        rng = self._world_rng
        drawn = [f for f in self.families if f != "paper"]
        if not drawn or ("paper" in self.families and rng.random() < self.cfg.paper_probability):
            return self._paper_entry()
        if (drawn[0] if len(drawn) == 1 else drawn[int(rng.integers(len(drawn)))]) == "uncertain":
            return self._uncertain_world(rng), self._paper_entry()[1]
        if len(self._pool) < self.cfg.world_pool or rng.random() < self.cfg.new_world_probability:
            world = self.randomize.draw(rng, self.nominal.cups.count)
            entry = (world, self._build(world.known(self.nominal)))
            if len(self._pool) >= self.cfg.world_pool:
                self._pool.pop(int(rng.integers(len(self._pool))))
            self._pool.append(entry)
            return entry
        return self._pool[int(rng.integers(len(self._pool)))]

    def _paper_entry(self):
        from waiter_env.env.randomization import World

        if self._paper is None:
            self._paper = (World(), self._build(self.nominal))
        return self._paper

    def _uncertain_world(self, rng: np.random.Generator):
        """A world of the bench's uncertain family (``draw_variants``' order): the truth is the plant's."""
        from waiter_env.env.randomization import World

        nominal = self.nominal
        truth = nominal.uncertainty.draw(rng, nominal.cups.mu, nominal.cups.count)
        return World(truth_seed=int(rng.integers(2**31)), mass_factor=truth["cup_mass_factor"], true_mu=truth["mu"],
                     true_cup_offsets_m=tuple(map(tuple, truth["cup_offsets_m"].tolist())),
                     com_height_factor=truth["com_height_factor"])

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if seed is not None or self._world_rng is None:
            self._world_rng = np.random.default_rng([int(self.np_random.integers(2**31)), 0x574F524C44])
        world, obj = self._world()
        self.controller = self._controller(obj)
        obs, info = self.env.reset(seed=int(self.np_random.integers(2**31 - 1)),
                                   options={"world": world, **self._reset_options(obj)})
        self._raw = obs
        self._slip = np.asarray(info["cup_slip_m"], float).copy()
        family = "paper" if world.is_nominal else "uncertain" if world.hides_cups else "randomized"
        self._world_name = family if world.is_nominal else f"{family} {world.truth_seed}"
        return self.controller.observation(obs), {"world": self._world_name}

    def step(self, action):
        u = self.controller.command(action, self._raw)
        s_old = float(self._raw[0])
        obs, _, term, trunc, info = self.env.step(u)
        self._raw = obs
        success = bool(info["is_success"])
        slip = np.asarray(info["cup_slip_m"], float)
        r = shaped_reward(self.cfg, float(obs[0]) - s_old, self.dt, slip - self._slip,
                          np.asarray(info["constraint_ratios"]["stick"], float), success,
                          info.get("failure") is not None)
        self._slip = slip.copy()
        return self.controller.observation(obs), float(r), bool(term), bool(trunc), {**info, "world": self._world_name}

    def render(self):
        return self.env.render()

    def close(self) -> None:
        if self.env is not None:
            self.env.close()
            self.env = None
