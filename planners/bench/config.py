"""What a bench run is: ``BenchConfig``, the methods and families, and the scenario draws
(``Variant``): what each method is told and what the plant simulates."""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from waiter_env.atomic import write_json
from waiter_env.control import with_cup_payload
from waiter_env.errors import WaiterError
from waiter_env.scenario import PAPER_SCENARIO, Scenario, load_scenario

METHODS = ("planner", "planner-robust", "oracle", "mpc", "toppra", "rl", "rl-reference", "rl-residual",
           "rl-residual-reference", "naive")
FAMILIES = ("paper", "randomized", "uncertain")
DEFAULT_FAMILIES = ("paper", "randomized")


class BenchError(WaiterError, ValueError):
    """A benchmark option is out of range."""


@dataclass(frozen=True)
class BenchConfig:
    """What ``run_bench`` runs (see the module docstring)."""

    episodes: int = 20
    seed: int = 0
    policy: str | None = None
    scenario: str = str(PAPER_SCENARIO)
    residual_policy: str | None = None  # rl-residual's policy zip (None: the shipped one for each family)
    families: tuple[str, ...] = DEFAULT_FAMILIES
    methods: tuple[str, ...] = METHODS
    mu_spread: float = 0.15
    cup_shift_m: float = 0.010
    mass_spread: float = 0.10
    naive_stick_ratio: float = 0.5
    naive_limit_ratio: float = 0.5
    max_steps: int = 1000  # control steps per episode (10 s)
    progress: bool = True

    @classmethod
    def from_cli(cls, episodes: int, seed: int, policy, scenario: str, families: str, methods: str | None,
                 residual_policy=None):
        fam = tuple(f.strip() for f in families.split(",") if f.strip())
        meth = METHODS if methods is None else tuple(m.strip() for m in methods.split(",") if m.strip())
        config = cls(episodes=episodes, seed=seed, policy=None if policy is None else str(policy),
                     scenario=str(scenario), families=fam, methods=meth,
                     residual_policy=None if residual_policy is None else str(residual_policy))
        config.check()
        return config

    def check(self) -> None:
        if self.episodes < 1:
            raise BenchError(f"--episodes must be >= 1, got {self.episodes}")
        bad = [f for f in self.families if f not in FAMILIES] or ([] if self.families else ["(none)"])
        if bad:
            raise BenchError(f"unknown scenario family {bad[0]!r} (known: {', '.join(FAMILIES)})")
        bad = [m for m in self.methods if m not in METHODS] or ([] if self.methods else ["(none)"])
        if bad:
            raise BenchError(f"unknown method {bad[0]!r} (known: {', '.join(METHODS)})")
        for policy in (self.policy, self.residual_policy):
            if policy is not None and not Path(policy).is_file():
                raise BenchError(f"policy file not found: {policy}")
        load_scenario(self.scenario)


@dataclass(frozen=True)
class Variant:
    """One scenario draw: factors and shifts applied to the nominal scenario (1 / 0: none).

    In the randomized family the planners are told mu_factor and cup_shift_m; in the uncertain
    family nobody is: cup_shift_m, payload_factor, true_mu and com_height_factor are the cups'
    truth (``[truth]``), drawn from the scenario's ``[uncertainty]``.
    """

    family: str
    index: int
    mu_factor: float = 1.0
    cup_shift_m: tuple = ()  # (n_cups, 2) x, y shifts in E, m
    truth_seed: int | None = None  # the plant's random true robot (None: the scenario's [truth])
    payload_factor: float = 1.0  # the cups' true mass over the nominal
    true_mu: float | None = None  # the cups' true mu (uncertain family; None: the known one)
    com_height_factor: float = 1.0  # the cups' true centre-of-mass height over the nominal

    @property
    def perturbed(self) -> bool:
        return self.family != "paper"


def draw_variants(config: BenchConfig, nominal: Scenario) -> list[Variant]:
    """The episodes' scenarios, family by family; the randomized ones from one seeded generator."""
    rng = np.random.default_rng(config.seed)
    hidden = np.random.default_rng([config.seed, 1])  # the uncertain family's: the others' draws stay as they were
    out = []
    for family in config.families:
        for k in range(config.episodes):
            if family == "paper":
                out.append(Variant("paper", k))
                continue
            if family == "uncertain":
                truth = nominal.uncertainty.draw(hidden, nominal.cups.mu, nominal.cups.count)
                out.append(Variant("uncertain", k, cup_shift_m=tuple(map(tuple, truth["cup_offsets_m"].tolist())),
                                   truth_seed=int(hidden.integers(2**31)), payload_factor=truth["cup_mass_factor"],
                                   true_mu=truth["mu"], com_height_factor=truth["com_height_factor"]))
                continue
            out.append(Variant(
                "randomized", k,
                mu_factor=float(rng.uniform(1 - config.mu_spread, 1 + config.mu_spread)),
                cup_shift_m=tuple(map(tuple, rng.uniform(-config.cup_shift_m, config.cup_shift_m,
                                                         (nominal.cups.count, 2)))),
                truth_seed=int(rng.integers(2**31)),
                payload_factor=float(rng.uniform(1 - config.mass_spread, 1 + config.mass_spread))))
    return out


def variant_scenarios(nominal: Scenario, v: Variant) -> tuple[Scenario, Scenario]:
    """(known, true): the scenario the planners see and the one the plant runs.

    paper: both the nominal scenario. randomized: the planners are told the draw's mu and cup
    positions exactly (no ``[uncertainty]``), not the robot or the cup mass. uncertain: they know
    the nominal scenario and its ranges; the plant runs the draw's true robot and cups.
    """
    if not v.perturbed:
        return nominal, nominal
    if v.family == "uncertain":
        true = nominal.with_random_truth(v.truth_seed).with_cup_truth(
            v.true_mu, v.payload_factor, np.asarray(v.cup_shift_m, float), v.com_height_factor)
        return nominal, true
    cups = np.asarray(nominal.cups.positions_m, float).copy()
    cups[:, :2] += np.asarray(v.cup_shift_m)
    known = nominal.replace(cups__mu=nominal.cups.mu * v.mu_factor, cups__positions_m=cups, uncertainty={})
    true = known.with_random_truth(v.truth_seed).replace(cups__mass_kg=nominal.cups.mass_kg * v.payload_factor)
    return known, true


def oracle_scenario(known: Scenario, true: Scenario) -> Scenario:
    """What the oracle is told: the cups' true world (mu, points, mass, fill) exactly, on the
    nominal robot like every method."""
    cups = true.true_cups()
    return known.replace(cups__mu=cups.mu, cups__positions_m=cups.positions_m, cups__mass_kg=cups.mass_kg,
                         cups__com_height_m=cups.com_height, uncertainty={})


def lowest_mu(known: Scenario) -> Scenario:
    """``known`` at the low end of its mu range (TOPP-RA's row plans for it)."""
    low = known.uncertainty.mu_range(known.cups.mu)[0]
    return known if low == known.cups.mu else known.replace(cups__mu=low)


def controller_model(known: Scenario, path: Path) -> Path:
    """The feed-forward's belief: the known scenario's nominal model carrying the nominal cups,
    written as an identified-model file (``standard_equivalent``) for EnvConfig(feedforward="identified")."""
    model = with_cup_payload(known.robot_model(), known.cups)
    write_json(path, {"standard_equivalent": model.standard_parameters().tolist(),
                      "note": "nominal parameters with the cups as a rigid payload (waiter bench)"})
    return path


