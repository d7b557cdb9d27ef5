"""The sentinel: a planner step that puts a known-good configuration into the plan every N trials,
and a monitor that watches its outcomes for drift with a Bernoulli CUSUM.

Planner step. `insert_sentinels` puts one sentinel trial before every block of `every` grid
trials and one after the last block; they are ordinary plan and journal rows with `sentinel = 1`
(the fits leave them out).

Monitor (Reynolds & Stoumbos 1999). For a fall of the sentinel's success rate from the baseline
p0 to p1 = p0 − drop, each sentinel outcome y (1 success, 0 failure) adds its log-likelihood
ratio: S ← max(0, S + y·ln(p1/p0) + (1 − y)·ln((1 − p1)/(1 − p0))); an alarm is S ≥ h.
The two scores are rounded to a lattice of step Δ = |ln(p1/p0)| / 20 (the success score is exactly
−20 Δ, the failure score the nearest multiple of Δ), so S lives on the integers m·Δ and the
in-control average run length ARL(h) — the mean number of sentinel trials to a false alarm when
the rate stays p0 — follows exactly from the absorbing Markov chain on S (Brook & Evans 1972):
ARL = (I − Q)⁻¹ 1 from S = 0. h is the smallest lattice value with ARL(h) ≥ the ARL asked for.
The baseline is given, or estimated from the first `warmup` sentinel outcomes (the Jeffreys
mean (k + ½)/(n + 1)); nothing can alarm before it is known. After an alarm the chart restarts
from 0 (the operator continued, or the run was stopped and resumed), so replaying a run's
sentinel outcomes in order rebuilds the monitor exactly as it was.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, replace
from typing import Any, Callable, Iterable

import numpy as np

from flexflip_cli.errors import InputError
from flexflip_cli.grid import PlannedTrial

SUCCESS_STEPS = 20  # lattice steps in the success score: the scores' rounding error is ≤ 2.5 %
DEFAULT_EVERY = 50
DEFAULT_DROP = 0.15
DEFAULT_ARL = 5000.0
DEFAULT_WARMUP = 20
MAX_LATTICE = 200_000  # h / Δ above this is refused (an ARL no sweep could reach)


@dataclass(frozen=True)
class SentinelSpec:
    """Where the sentinel runs (mm, mm, deg), how often (grid trials), and what its chart detects."""

    x_mm: float
    z_mm: float
    theta_deg: float
    every: int = DEFAULT_EVERY
    baseline: float | None = None
    drop: float = DEFAULT_DROP
    arl: float = DEFAULT_ARL
    warmup: int = DEFAULT_WARMUP

    def __post_init__(self) -> None:
        for name in ("x_mm", "z_mm", "theta_deg"):
            if not math.isfinite(getattr(self, name)):
                raise InputError(f"--sentinel: {name} must be finite, got {getattr(self, name)}")
        if self.every < 1:
            raise InputError(f"--sentinel-every must be >= 1, got {self.every}")
        if self.baseline is not None and not 0.0 < self.baseline < 1.0:
            raise InputError(f"--sentinel-baseline must be between 0 and 1 (exclusive), got {self.baseline:g}")
        if not 0.0 < self.drop < 1.0:
            raise InputError(f"--sentinel-drop must be between 0 and 1 (exclusive), got {self.drop:g}")
        if self.baseline is not None and self.drop >= self.baseline:
            raise InputError(f"--sentinel-drop {self.drop:g} must be below the baseline {self.baseline:g}")
        if not (math.isfinite(self.arl) and 2.0 <= self.arl <= 1e7):
            raise InputError(f"--sentinel-arl must be between 2 and 1e7 sentinel trials, got {self.arl:g}")
        if self.warmup < 1:
            raise InputError(f"--sentinel-warmup must be >= 1, got {self.warmup}")

    @classmethod
    def parse(cls, text: str, **options: Any) -> SentinelSpec:
        """From `X,Z,THETA` (mm, mm, deg) and the other options."""
        try:
            x, z, t = (float(p) for p in text.split(","))
        except ValueError:
            raise InputError(f"--sentinel: expected X,Z,THETA, got {text!r}") from None
        return cls(x, z, t, **options)

    def to_mapping(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_mapping(cls, data: dict[str, Any]) -> SentinelSpec:
        return cls(**{k: data[k] for k in cls.__dataclass_fields__ if k in data})

    def describe(self) -> str:
        return f"x {self.x_mm:g} mm, z {self.z_mm:g} mm, θ {self.theta_deg:g}°"


def insert_sentinels(plan: list[PlannedTrial], spec: SentinelSpec, *, before: list[PlannedTrial] = (),
                     final: bool = True, batch: int | None = None) -> list[PlannedTrial]:
    """The plan with a sentinel trial before every `every` non-sentinel trials and one after the last.

    `before` is what is already planned (an adaptive run's earlier batches): the count and the
    trial indices go on from it; `final=False` leaves out the closing sentinel (the design goes
    on); new sentinel trials carry `batch`.
    """
    n_trials = sum(1 for t in before if not t.sentinel)
    n_sent = len(before) - n_trials
    out: list[PlannedTrial] = []

    def sentinel() -> None:
        nonlocal n_sent
        out.append(PlannedTrial(0, -1, n_sent, spec.x_mm, spec.z_mm, spec.theta_deg, batch, sentinel=True))
        n_sent += 1

    for i, t in enumerate(plan):
        if (n_trials + i) % spec.every == 0:
            sentinel()
        out.append(t)
    if final:
        sentinel()
    return [replace(t, trial_index=len(before) + k) for k, t in enumerate(out)]


# --- the chart -----------------------------------------------------------------------------


@dataclass(frozen=True)
class Chart:
    """A Bernoulli CUSUM for p0 → p1 on a lattice of step `delta`: integer scores and threshold."""

    p0: float
    p1: float
    delta: float
    success_step: int  # < 0
    failure_step: int  # > 0
    h_steps: int

    @property
    def h(self) -> float:
        return self.h_steps * self.delta

    def arl(self, p_success: float | None = None) -> float:
        """Mean sentinel trials to an alarm from S = 0 when the true rate is `p_success` (default p0)."""
        return average_run_length(self.success_step, self.failure_step, self.h_steps, self.p0 if p_success is None else p_success)

    def alarm_probability(self, n: int, p_success: float | None = None) -> float:
        """P(an alarm within n sentinel trials from S = 0) at the true rate `p_success`."""
        p = self.p0 if p_success is None else p_success
        q = _transient_matrix(self.success_step, self.failure_step, self.h_steps, p)
        dist = np.zeros(self.h_steps)
        dist[0] = 1.0
        qt = q.T.tocsr()
        for _ in range(n):
            dist = qt @ dist
        return float(1.0 - dist.sum())


def chart_scores(p0: float, p1: float) -> tuple[float, int, int]:
    """(Δ, success step, failure step) of the lattice CUSUM for p0 → p1 (p1 < p0)."""
    a = math.log(p1 / p0)
    b = math.log((1.0 - p1) / (1.0 - p0))
    delta = -a / SUCCESS_STEPS
    return delta, -SUCCESS_STEPS, max(1, round(b / delta))


def _transient_matrix(success_step: int, failure_step: int, h_steps: int, p: float):
    """Q[i, j] = P(S: i → j) among the states 0..h−1 (the rest of each row goes to the alarm),
    as a sparse matrix: two entries a row."""
    from scipy import sparse

    i = np.arange(h_steps)
    up = i + failure_step
    inside = up < h_steps
    rows = np.concatenate([i, i[inside]])
    cols = np.concatenate([np.maximum(i + success_step, 0), up[inside]])
    vals = np.concatenate([np.full(h_steps, p), np.full(int(inside.sum()), 1.0 - p)])
    return sparse.csr_matrix((vals, (rows, cols)), shape=(h_steps, h_steps))


def average_run_length(success_step: int, failure_step: int, h_steps: int, p: float) -> float:
    """Zero-state ARL of the lattice CUSUM with alarm at S ≥ h_steps, true success rate p."""
    if h_steps <= 0:
        return 1.0
    from scipy import sparse
    from scipy.sparse.linalg import spsolve

    q = _transient_matrix(success_step, failure_step, h_steps, p)
    return float(spsolve((sparse.identity(h_steps, format="csc") - q).tocsc(), np.ones(h_steps))[0])


def design_chart(p0: float, drop: float, arl: float) -> Chart:
    """The chart for p0 → p0 − drop whose in-control ARL is the first lattice value ≥ `arl`."""
    p1 = p0 - drop if p0 - drop > 0.0 else p0 / 2.0
    delta, s_step, f_step = chart_scores(p0, p1)

    def arl_at(h: int) -> float:
        return average_run_length(s_step, f_step, h, p0)

    lo, hi = 0, max(f_step, 1)
    while arl_at(hi) < arl:
        lo, hi = hi, hi * 2
        if hi > MAX_LATTICE:
            raise InputError(f"--sentinel-arl {arl:g} needs a threshold beyond {MAX_LATTICE} lattice steps")
    while hi - lo > 1:  # ARL grows with h: the smallest h with ARL ≥ arl
        mid = (lo + hi) // 2
        lo, hi = (mid, hi) if arl_at(mid) < arl else (lo, mid)
    return Chart(p0, p1, delta, s_step, f_step, hi)


def estimate_baseline(successes: int, n: int) -> float:
    """The Jeffreys posterior mean of a rate from k successes in n trials."""
    return (successes + 0.5) / (n + 1.0)


# --- the monitor -----------------------------------------------------------------------------


@dataclass(frozen=True)
class Alarm:
    """The chart crossed h at a sentinel trial: what to tell the operator."""

    message: str
    details: dict[str, Any]


@dataclass
class SentinelMonitor:
    """Feeds sentinel outcomes to the chart; say `acknowledge()` after an alarm to restart it."""

    spec: SentinelSpec
    chart: Chart | None = None
    s_steps: int = 0
    n: int = 0
    successes: int = 0
    alarms: int = 0
    warm: list[bool] = field(default_factory=list)
    # Sentinel trials since S last stood at 0: the CUSUM's estimate of when the drift began.
    run_n: int = 0
    run_successes: int = 0
    last_trial: int | None = None

    def __post_init__(self) -> None:
        if self.chart is None and self.spec.baseline is not None:
            self.chart = design_chart(self.spec.baseline, self.spec.drop, self.spec.arl)

    @classmethod
    def replay(cls, spec: SentinelSpec, history: Iterable[tuple[int, bool]]) -> SentinelMonitor:
        """The monitor after the journal's sentinel outcomes (trial_index, success), in run order."""
        m = cls(spec)
        for trial_index, success in history:
            if m.observe(success, trial_index) is not None:
                m.acknowledge()
        return m

    @property
    def cusum(self) -> float:
        return self.s_steps * self.chart.delta if self.chart else 0.0

    def observe(self, success: bool, trial_index: int | None = None) -> Alarm | None:
        """One sentinel outcome; an Alarm if the chart crosses h with it."""
        self.n += 1
        self.successes += int(success)
        self.last_trial = trial_index
        if self.chart is None:
            self.warm.append(bool(success))
            if len(self.warm) >= self.spec.warmup:
                p0 = min(estimate_baseline(sum(self.warm), len(self.warm)), 0.999)
                self.chart = design_chart(p0, self.spec.drop, self.spec.arl)
            return None
        c = self.chart
        self.s_steps = max(0, self.s_steps + (c.success_step if success else c.failure_step))
        if self.s_steps == 0:
            self.run_n = self.run_successes = 0
        else:
            self.run_n += 1
            self.run_successes += int(success)
        if self.s_steps < c.h_steps:
            return None
        self.alarms += 1
        rate = self.run_successes / self.run_n
        where = f" at trial {trial_index}" if trial_index is not None else ""
        message = (
            f"sentinel alarm{where}: success at the sentinel ({self.spec.describe()}) fell from its baseline "
            f"{c.p0:.0%} to {self.run_successes}/{self.run_n} ({rate:.0%}) over its last {self.run_n} trials "
            f"(CUSUM {self.cusum:.2f} >= h {c.h:.2f}, in-control ARL {self.spec.arl:g} sentinel trials); "
            "rig safe; resume with --resume"
        )
        return Alarm(message, self.summary())

    def acknowledge(self) -> None:
        """Restart the chart after an alarm (the operator continued, or the run was resumed)."""
        self.s_steps = 0
        self.run_n = self.run_successes = 0

    def summary(self) -> dict[str, Any]:
        """The sentinel's running figures, for `status` and the event log."""
        c = self.chart
        return {
            "config": {"x_mm": self.spec.x_mm, "z_mm": self.spec.z_mm, "theta_deg": self.spec.theta_deg},
            "every": self.spec.every,
            "n": self.n,
            "successes": self.successes,
            "rate": self.successes / self.n if self.n else None,
            "baseline": c.p0 if c else None,
            "baseline_estimated": self.spec.baseline is None,
            "p1": c.p1 if c else None,
            "cusum": round(self.cusum, 4),
            "h": round(c.h, 4) if c else None,
            "arl": self.spec.arl,
            "alarms": self.alarms,
            "recent": {"n": self.run_n, "successes": self.run_successes},
            "warmup_left": 0 if c else self.spec.warmup - len(self.warm),
        }


def plan_summary(spec: SentinelSpec, n_sentinel: int) -> dict[str, Any]:
    """What `flexflip plan` says of a sentinel: its trials and, with a baseline, its chart."""
    out: dict[str, Any] = {**spec.to_mapping(), "n_trials": n_sentinel, "chart": None}
    if spec.baseline is not None:
        c = design_chart(spec.baseline, spec.drop, spec.arl)
        out["chart"] = {
            "p0": c.p0, "p1": c.p1, "h": c.h, "arl_in_control": c.arl(), "arl_at_p1": c.arl(c.p1),
            "false_alarm_probability": c.alarm_probability(n_sentinel),
        }  # fmt: skip
    return out


def format_plan_summary(s: dict[str, Any]) -> str:
    head = f"sentinel   {s['n_trials']} trials at x {s['x_mm']:g} z {s['z_mm']:g} θ {s['theta_deg']:g}, one every {s['every']}"
    c = s["chart"]
    if c is None:
        return head + f"; baseline from the first {s['warmup']}, then a CUSUM for a drop of {s['drop']:g}"
    return (
        f"{head}\nchart      CUSUM {c['p0']:g} → {c['p1']:.2f}: h {c['h']:.2f}, in-control ARL {c['arl_in_control']:.0f} "
        f"sentinel trials, ARL at {c['p1']:.2f} {c['arl_at_p1']:.1f}; P(false alarm in this plan) "
        f"{100 * c['false_alarm_probability']:.1f} %"
    )



class SharedChart:
    """The sentinel chart of a run several rigs share (a shared store): each judged sentinel
    trial goes on the chart after every sentinel trial committed before it in run order, whichever
    rig ran them, so every worker watches the one chart `status --store` shows. An alarm is the
    worker's that ran the trial crossing h; it pauses or stops that worker as on one rig."""

    def __init__(self, spec: SentinelSpec, history: Callable[[], list[tuple[int, bool]]]) -> None:
        self.spec = spec
        self._history = history
        self.monitor = SentinelMonitor.replay(spec, history())

    def observe(self, success: bool, trial_index: int | None = None) -> Alarm | None:
        before = [(i, s) for i, s in self._history() if trial_index is None or i < trial_index]
        self.monitor = SentinelMonitor.replay(self.spec, before)
        return self.monitor.observe(success, trial_index)

    def acknowledge(self) -> None:
        self.monitor.acknowledge()

    def summary(self) -> dict[str, Any]:
        return self.monitor.summary()

def format_summary(s: dict[str, Any]) -> str:
    """One line for `flexflip status`."""
    cfg = s["config"]
    where = f"x {cfg['x_mm']:g} z {cfg['z_mm']:g} θ {cfg['theta_deg']:g}"
    rate = f"{s['successes']}/{s['n']} ({100 * s['rate']:.1f} %)" if s["n"] else "no trials yet"
    if s["h"] is None:
        chart = f"baseline after {s['warmup_left']} more"
    else:
        est = " est." if s["baseline_estimated"] else ""
        chart = f"baseline {100 * s['baseline']:.1f} %{est}, CUSUM {s['cusum']:.2f} / h {s['h']:.2f}"
    return f"sentinel  {where}: {rate}, {chart}, alarms {s['alarms']}"
