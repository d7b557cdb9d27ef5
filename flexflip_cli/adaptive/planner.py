"""The adaptive planner: the runner asks it for the next batch; it answers from the journal alone.

Its state is rebuilt on every call from the judged trials, the number of trials planned so far
and the run's seed (the random numbers of batch k come from the seed and k), so a run killed at
any moment and resumed asks for, and gets, the same next batch.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Protocol

import numpy as np

from flexflip_cli.adaptive.design import (
    TARGETS, X_RULES, Candidates, Summary, analyse, greedy_batch, no_band, score, serpentine, space_filling, stop_rule,
    target_weights,
)
from flexflip_cli.model.band import X_SHAPES, Frame, Observations, fit_posterior
# The decision's text moved to adaptive.text (no numpy, for `status`); importable from here as before.
from flexflip_cli.adaptive.text import decision_line, targets_text, undecided_text  # noqa: F401
from flexflip_cli.errors import InputError
from flexflip_cli.grid import GridSpec, PlannedTrial

NO_BAND = ("no configuration of the grid reaches the threshold (two posteriors in a row): the band lies "
           "outside the grid or peaks below the threshold; widen --theta or --z, or check the rig")

# Tags the planner's random streams, so they never coincide with the mock rig's per-trial seeds.
_STREAM = 0xADA


@dataclass(frozen=True)
class AdaptiveSettings:
    """Targets and budget of an adaptive sweep (deg/mm, deg, probability, trials)."""

    target_slope: float = 0.05
    target_theta: float = 0.5
    target_p_interval: float = 0.9
    max_trials: int = 1820
    batch: int = 40
    initial: int | None = None
    n_particles: int = 2000
    threshold: float = 0.6
    x_fraction: float = 0.7
    # What the user asked for: the design aims at, and stops on, these only (`--targets`).
    targets: tuple[str, ...] = TARGETS
    # How the x interval counts a cell (`--x-rule`): `grid`, as the full grid's threshold method
    # expects to find it feasible (the grid's repeats); `rates`, when its success probability ≥ threshold.
    x_rule: str = "grid"
    # The indifference zone around the x rule's cut (`--x-tolerance`, count/best): an x whose
    # count/best lies within it with P ≥ target_p_interval is `at the cut`, decided. None: the
    # rule of runs made before verdicts (the x interval settled with P ≥ target_p_interval).
    x_tolerance: float | None = 0.05
    # The band model's x-shape (model/band.py). `pooled`: the quadratic of `smooth` plus each x's
    # own departure from it, pooled toward it. The design's trials are sparse by intent: a free
    # shape's per-x counts, each from a few dozen trials, scatter the x interval, and a quadratic
    # alone reads a plateau or a cliff in x with false confidence, so that x verdicts came out
    # wrong in a fifth of benchmark runs (bench_verdicts.py). `fit` of the run uses it too.
    x_shape: str = "pooled"

    @property
    def first_batch(self) -> int:
        """Trials of the space-filling first batch (default: twice --batch)."""
        return self.initial if self.initial is not None else 2 * self.batch

    def checked(self, grid: GridSpec) -> AdaptiveSettings:
        """Refuse settings and grids the design cannot work with (InputError, nothing written)."""
        for name, value in (("--target-slope", self.target_slope), ("--target-theta", self.target_theta)):
            if not (math.isfinite(value) and value > 0):
                raise InputError(f"{name} must be > 0, got {value:g}")
        unknown = [t for t in self.targets if t not in TARGETS]
        if unknown or not self.targets:
            raise InputError(f"--targets takes a comma-separated subset of {','.join(TARGETS)}, got "
                             f"{','.join(self.targets) or 'nothing'}")
        if self.x_tolerance is not None and not (math.isfinite(self.x_tolerance) and 0 <= self.x_tolerance < 1):
            raise InputError(f"--x-tolerance must be in [0, 1), got {self.x_tolerance:g}")
        if self.x_shape not in X_SHAPES:
            raise InputError(f"the x-shape takes {' or '.join(X_SHAPES)}, got {self.x_shape!r}")
        if self.x_rule not in X_RULES:
            raise InputError(f"--x-rule takes {' or '.join(X_RULES)}, got {self.x_rule!r}")
        if not 0 < self.target_p_interval < 1:
            raise InputError(f"the interval probability target must be in (0, 1), got {self.target_p_interval:g}")
        if self.batch < 1:
            raise InputError(f"--batch must be >= 1, got {self.batch}")
        if self.first_batch < 1:
            raise InputError(f"the first batch must have >= 1 trial, got {self.first_batch}")
        if self.max_trials < self.first_batch:
            raise InputError(f"--max-trials {self.max_trials} is smaller than the first batch ({self.first_batch} trials)")
        for axis, values in (("z", grid.z.values()), ("theta", grid.theta.values())):
            if values.size < 2:
                raise InputError(f"--adaptive needs at least two {axis} values in the grid (a slope needs a spread)")
        return self

    def to_mapping(self) -> dict[str, Any]:
        return {
            "target_slope": self.target_slope, "target_theta": self.target_theta,
            "target_p_interval": self.target_p_interval, "max_trials": self.max_trials,
            "batch": self.batch, "initial": self.first_batch, "n_particles": self.n_particles,
            "threshold": self.threshold, "x_fraction": self.x_fraction, "targets": list(self.targets),
            "x_rule": self.x_rule, "x_tolerance": self.x_tolerance, "x_shape": self.x_shape,
        }

    @classmethod
    def from_mapping(cls, data: dict[str, Any]) -> AdaptiveSettings:
        kw = {k: data[k] for k in cls.__dataclass_fields__ if k in data}
        if "targets" in kw:  # JSON keeps a list; runs made before --targets aimed at all three
            kw["targets"] = tuple(kw["targets"])
        kw.setdefault("x_rule", "rates")  # runs made before --x-rule counted cells by their rates
        kw.setdefault("x_tolerance", None)  # runs made before verdicts stop as they always did
        kw.setdefault("x_shape", "smooth")
        return cls(**kw)


@dataclass(frozen=True)
class Decision:
    """One design step: the configurations chosen (candidate indices, run order) and why."""

    batch: int
    n_trials_before: int
    configs: list[int]
    stop: bool
    reason: str
    summary: Summary | None
    weights: dict[str, float] = field(default_factory=dict)
    choose_s: float = 0.0

    def to_json(self, cand: Candidates, settings: AdaptiveSettings) -> dict[str, Any]:
        return {
            "batch": self.batch,
            "n_trials_before": self.n_trials_before,
            "n_chosen": len(self.configs),
            "configs": [[float(v) for v in cand.configs[i]] for i in self.configs],
            "stop": self.stop,
            "reason": self.reason,
            "weights": {k: round(v, 4) for k, v in self.weights.items()},
            "law": self.summary.to_json() if self.summary else None,
            "targets": {"slope": settings.target_slope, "theta": settings.target_theta,
                        "p_interval": settings.target_p_interval, "asked": list(settings.targets)},
            "choose_s": round(self.choose_s, 3),
            "x_fraction": settings.x_fraction,
            "x_rule": settings.x_rule,
        }


def candidates_for(grid: GridSpec) -> Candidates:
    return Candidates.from_axes(grid.x.values(), grid.z.values(), grid.theta.values(), grid.repeats)


def decide(settings: AdaptiveSettings, cand: Candidates, judged: np.ndarray, n_planned: int,
           batch: int, seed: int, previous: dict[str, Any] | None = None) -> Decision:
    """The next design step from the judged trials (rows x, z, θ, success), the trials planned and
    the previous step's law as the journal keeps it (`Decision.to_json()["law"]`; None before any)."""
    t0 = time.perf_counter()
    rng = np.random.default_rng([seed, _STREAM, batch])
    if n_planned == 0:
        picks = serpentine(space_filling(cand, settings.first_batch, rng), cand)
        return Decision(batch, 0, picks, False, "space-filling first batch", None, {}, time.perf_counter() - t0)
    judged = np.asarray(judged, float).reshape(-1, 4)
    obs = Observations.from_trials(judged[:, 0], judged[:, 1], judged[:, 2], judged[:, 3])
    particles = fit_posterior(_frame(cand, settings), obs, rng, settings.n_particles)
    analysis = analyse(particles, cand, obs.n_trials, settings.threshold, settings.x_fraction, settings.x_rule,
                       settings.x_tolerance, settings.target_p_interval)
    s = analysis.summary
    if stop_rule(s.to_json(), previous, settings.target_slope, settings.target_theta, settings.target_p_interval,
                 settings.targets):
        return Decision(batch, n_planned, [], True, "targets met", s, {}, time.perf_counter() - t0)
    if no_band(s.to_json(), previous, settings.target_p_interval):
        return Decision(batch, n_planned, [], True, NO_BAND, s, {}, time.perf_counter() - t0)
    room = settings.max_trials - n_planned
    if room <= 0:
        return Decision(batch, n_planned, [], True, f"--max-trials {settings.max_trials} reached", s, {},
                        time.perf_counter() - t0)
    weights = target_weights(s, settings.target_slope, settings.target_theta, settings.target_p_interval,
                             settings.targets)
    scores = score(analysis, weights)
    picks = serpentine(greedy_batch(scores, cand, min(settings.batch, room)), cand)
    return Decision(batch, n_planned, picks, False, "expected information gain about the targets", s, weights,
                    time.perf_counter() - t0)


def _frame(cand: Candidates, settings: AdaptiveSettings) -> Frame:
    """The band model's coordinates on the candidate grid, with the settings' x-shape."""
    return Frame.from_axes(cand.xs, cand.zs, cand.thetas, settings.x_shape)


def plan_rows(decision: Decision, cand: Candidates, planned: list[PlannedTrial]) -> list[PlannedTrial]:
    """The decision as plan rows: trial indices continue the plan, repeats count per configuration."""
    seen: dict[int, int] = {}
    for t in planned:
        seen[t.config_index] = max(seen.get(t.config_index, -1), t.repeat)
    rows = []
    for offset, ci in enumerate(decision.configs):
        rep = seen.get(ci, -1) + 1
        seen[ci] = rep
        x, z, th = (float(v) for v in cand.configs[ci])
        rows.append(PlannedTrial(len(planned) + offset, ci, rep, x, z, th, decision.batch))
    return rows


@dataclass(frozen=True)
class Batch:
    """What a planner hands the runner: trials to append to the plan (none: the sweep is done)."""

    number: int
    trials: list[PlannedTrial]
    decision: dict[str, Any]


class JournalReader(Protocol):
    """The part of a run store the planner reads."""

    def plan(self) -> list[PlannedTrial]: ...
    def judged_trials(self) -> list[tuple[float, float, float, int]]: ...
    def batches(self) -> list[dict[str, Any]]: ...


class AdaptivePlanner:
    """Chooses each next batch of an adaptive sweep from what the journal holds (and, with a
    sentinel, places its trials among the design's)."""

    def __init__(self, grid: GridSpec, settings: AdaptiveSettings, seed: int,
                 on_decision: Callable[[dict[str, Any]], None] | None = None, sentinel: Any = None) -> None:
        self.grid = grid
        self.settings = settings
        self.seed = seed
        self.sentinel = sentinel
        self.cand = candidates_for(grid)
        self.on_decision = on_decision or (lambda d: None)

    @property
    def budget(self) -> int:
        if self.sentinel is None:
            return self.settings.max_trials
        return self.settings.max_trials + math.ceil(self.settings.max_trials / self.sentinel.every) + 1

    def next_batch(self, store: JournalReader) -> Batch | None:
        done = store.batches()
        planned = store.plan()
        if done and done[-1].get("stop"):
            return None
        number = len(done)
        judged = np.asarray(store.judged_trials(), float).reshape(-1, 4)
        previous = done[-1].get("law") if done else None
        design = [t for t in planned if not t.sentinel]
        decision = decide(self.settings, self.cand, judged, len(design), number, self.seed, previous)
        record = decision.to_json(self.cand, self.settings)
        self.on_decision(record)
        rows = plan_rows(decision, self.cand, design)
        if self.sentinel is not None:
            # Placed as in a grid sweep, counted across batches; the design never sees them
            # (--max-trials and the posterior count design trials only).
            from flexflip_cli.sentinel import insert_sentinels

            rows = insert_sentinels(rows, self.sentinel, before=planned, final=decision.stop, batch=number)
        return Batch(number, rows, record)


def summarise(grid: GridSpec, settings: AdaptiveSettings, judged: np.ndarray, seed: int = 0) -> Summary:
    """The posterior's law and x interval for any set of judged trials (rows x, z, θ, success)."""
    cand = candidates_for(grid)
    judged = np.asarray(judged, float).reshape(-1, 4)
    obs = Observations.from_trials(judged[:, 0], judged[:, 1], judged[:, 2], judged[:, 3])
    particles = fit_posterior(_frame(cand, settings), obs, np.random.default_rng([seed, _STREAM, 1 << 20]),
                              settings.n_particles)
    return analyse(particles, cand, obs.n_trials, settings.threshold, settings.x_fraction, settings.x_rule,
                   settings.x_tolerance, settings.target_p_interval).summary


@dataclass(frozen=True)
class Simulation:
    """An adaptive sweep run on an outcome model without a rig (plan --adaptive, benchmarks)."""

    trials: np.ndarray           # (n, 5): x, z, θ, success, batch
    decisions: list[Decision]

    @property
    def final(self) -> Summary | None:
        return self.decisions[-1].summary


def simulate(grid: GridSpec, settings: AdaptiveSettings, seed: int, model: Any) -> Simulation:
    """Run the design on `model` (an outcome model with `decide(x, z, θ, rng)`), trial seeds as the
    mock rig draws them ([seed, trial_index]), no faults."""
    cand = candidates_for(grid)
    rows: list[tuple[float, float, float, float, float]] = []
    decisions = []
    while True:
        judged = np.array([r[:4] for r in rows], float).reshape(-1, 4)
        previous = decisions[-1].to_json(cand, settings)["law"] if decisions else None
        d = decide(settings, cand, judged, len(rows), len(decisions), seed, previous)
        decisions.append(d)
        if d.stop:
            return Simulation(np.array(rows, float).reshape(-1, 5), decisions)
        for ci in d.configs:
            x, z, th = (float(v) for v in cand.configs[ci])
            j = model.decide(x, z, th, np.random.default_rng([seed, len(rows)]))
            rows.append((x, z, th, 1.0 if j.outcome == "success" else 0.0, float(d.batch)))
