"""Do the rigs of a shared run agree? Per-rig success rates at the configurations they share.

Rigs are never identical (another arm's calibration, another hand's fingers), and a pooled fit
hides a difference between them. For every pair of rigs, over the configurations both ran:

- each rig's success rate there, with a 95 % Wilson interval (scipy's binomtest);
- the Cochran–Mantel–Haenszel test of "same success odds", stratified by configuration (so a
  rig that happened to draw more trials near the band is not taken for a better rig), with the
  Mantel–Haenszel common odds ratio; continuity-corrected, χ² with 1 degree of freedom;
- Holm's step-down adjustment over the pairs; a pair whose adjusted p is below `alpha` is
  reported as a warning: pool those rigs only with the rig in the model.

Only success / failure trials count. A run whose rows carry no rig identity is one rig.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from itertools import combinations

import numpy as np
import pandas as pd

from flexflip_cli.analysis.load import counted_trials

CONFIG = ["x_mm", "z_mm", "theta_deg"]
ALPHA = 0.05


def wilson95(k: int, n: int) -> tuple[float, float] | None:
    if n == 0:
        return None
    from scipy.stats import binomtest

    ci = binomtest(int(k), int(n)).proportion_ci(confidence_level=0.95, method="wilson")
    return (float(ci.low), float(ci.high))


def rig_labels(df: pd.DataFrame) -> pd.Series:
    """One label per row: `profile@host`, with the profile hash added where one name has several."""
    if "rig_profile" not in df.columns or df["rig_profile"].isna().all():
        return pd.Series("(one rig)", index=df.index)
    profile = df["rig_profile"].fillna("?").astype(str)
    host = df["rig_host"].fillna("?").astype(str) if "rig_host" in df.columns else pd.Series("?", index=df.index)
    label = profile + "@" + host
    if "rig_profile_hash" in df.columns:
        digest = df["rig_profile_hash"].fillna("").astype(str)
        several = digest.groupby(label).transform("nunique") > 1
        label = label.where(~several, label + "#" + digest.str[:6])
    return label


def cmh_test(a: np.ndarray, b: np.ndarray, c: np.ndarray, d: np.ndarray, *, correction: bool = True
             ) -> tuple[float, float, float | None]:
    """(statistic, p, Mantel–Haenszel odds ratio) over 2×2 strata [[a, b], [c, d]] (rows: rigs;
    columns: success, failure). Strata with fewer than two trials carry no information."""
    from scipy.stats import chi2

    a, b, c, d = (np.asarray(v, float) for v in (a, b, c, d))
    n = a + b + c + d
    use = n >= 2
    a, b, c, d, n = a[use], b[use], c[use], d[use], n[use]
    expected = (a + b) * (a + c) / n
    variance = (a + b) * (c + d) * (a + c) * (b + d) / (n * n * (n - 1))
    v = float(variance.sum())
    num_or, den_or = float((a * d / n).sum()), float((b * c / n).sum())
    odds = num_or / den_or if den_or > 0 else (None if num_or == 0 else float("inf"))
    if v <= 0:
        return 0.0, 1.0, odds
    dev = abs(float((a - expected).sum()))
    if correction:
        dev = max(0.0, dev - 0.5)
    stat = dev * dev / v
    return stat, float(chi2.sf(stat, 1)), odds


def holm(p: list[float]) -> list[float]:
    """Holm's step-down adjusted p-values (family-wise error over the list)."""
    m = len(p)
    order = np.argsort(p)
    adjusted = np.empty(m)
    running = 0.0
    for rank, i in enumerate(order):
        running = max(running, min(1.0, (m - rank) * p[i]))
        adjusted[i] = running
    return adjusted.tolist()


@dataclass(frozen=True)
class RigRate:
    rig: str
    trials: int  # counted trials of this rig, all configurations
    shared_trials: int  # counted trials at configurations another rig also ran
    shared_successes: int
    rate_ci95: tuple[float, float] | None

    @property
    def rate(self) -> float | None:
        return self.shared_successes / self.shared_trials if self.shared_trials else None


@dataclass(frozen=True)
class RigPair:
    a: str
    b: str
    n_configs: int
    a_rate: float | None
    a_ci95: tuple[float, float] | None
    b_rate: float | None
    b_ci95: tuple[float, float] | None
    odds_ratio: float | None
    statistic: float
    p: float
    p_holm: float

    @property
    def differ(self) -> bool:
        return self.p_holm < ALPHA


@dataclass(frozen=True)
class RigComparison:
    rigs: list[RigRate]
    pairs: list[RigPair]
    n_shared_configs: int
    warnings: list[str] = field(default_factory=list)

    def to_json(self) -> dict[str, object]:
        return {
            "test": "Cochran-Mantel-Haenszel (strata: configurations both rigs ran; continuity-corrected, 1 df), "
                    "Holm-adjusted over rig pairs",
            "alpha": ALPHA,
            "n_shared_configs": self.n_shared_configs,
            "rigs": [{"rig": r.rig, "trials": r.trials, "shared_trials": r.shared_trials,
                      "shared_successes": r.shared_successes, "rate": r.rate,
                      "rate_ci95": list(r.rate_ci95) if r.rate_ci95 else None} for r in self.rigs],
            "pairs": [{"a": p.a, "b": p.b, "n_configs": p.n_configs, "a_rate": p.a_rate,
                       "a_ci95": list(p.a_ci95) if p.a_ci95 else None, "b_rate": p.b_rate,
                       "b_ci95": list(p.b_ci95) if p.b_ci95 else None,
                       "odds_ratio": p.odds_ratio if p.odds_ratio is None or np.isfinite(p.odds_ratio) else None,
                       "statistic": p.statistic, "p": p.p, "p_holm": p.p_holm, "differ": p.differ}
                      for p in self.pairs],
            "warnings": self.warnings,
        }

    def format(self) -> str:
        def pct(rate, ci):
            if rate is None:
                return "–"
            return f"{100 * rate:5.1f} % [{100 * ci[0]:.1f}, {100 * ci[1]:.1f}]"

        lines = [f"rigs      {len(self.rigs)}, {self.n_shared_configs} configurations run by more than one rig"]
        width = max([len(r.rig) for r in self.rigs] + [3])
        lines.append(f"{'rig'.ljust(width)}  trials  at shared  success at shared (95 % Wilson)")
        for r in self.rigs:
            lines.append(f"{r.rig.ljust(width)}  {r.trials:6d}  {r.shared_trials:9d}  "
                         f"{r.shared_successes}/{r.shared_trials}  {pct(r.rate, r.rate_ci95)}")
        if self.pairs:
            lines.append("pairs     Cochran–Mantel–Haenszel by configuration, Holm-adjusted p")
        for p in self.pairs:
            odds = "–" if p.odds_ratio is None else f"{p.odds_ratio:.2f}"
            lines.append(f"  {p.a} vs {p.b}: {p.n_configs} configs, {pct(p.a_rate, p.a_ci95)} vs "
                         f"{pct(p.b_rate, p.b_ci95)}, MH odds ratio {odds}, p {p.p:.3g} (Holm {p.p_holm:.3g})"
                         + ("  DIFFER" if p.differ else ""))
        return "\n".join(lines)


def compare_rigs(df: pd.DataFrame) -> RigComparison:
    """Per-rig success rates at shared configurations, and which rigs differ beyond chance."""
    counted = counted_trials(df).copy()
    counted["rig"] = rig_labels(counted)
    cells = counted.groupby(["rig", *CONFIG])["success"].agg(["size", "sum"]).reset_index()
    cells.columns = ["rig", *CONFIG, "n", "k"]
    rigs_per_config = cells.groupby(CONFIG)["rig"].transform("nunique")
    shared = cells[rigs_per_config > 1]
    n_shared = int(shared[CONFIG].drop_duplicates().shape[0])
    names = sorted(counted["rig"].unique().tolist())
    rates = []
    for rig in names:
        mine = shared[shared["rig"] == rig]
        n, k = int(mine["n"].sum()), int(mine["k"].sum())
        rates.append(RigRate(rig, int((counted["rig"] == rig).sum()), n, k, wilson95(k, n)))
    raw = []
    for a, b in combinations(names, 2):
        both = cells[cells["rig"] == a].merge(cells[cells["rig"] == b], on=CONFIG, suffixes=("_a", "_b"))
        ka, na, kb, nb = (both[c].to_numpy(float) for c in ("k_a", "n_a", "k_b", "n_b"))
        stat, p, odds = cmh_test(ka, na - ka, kb, nb - kb)
        sa, ta, sb, tb = int(ka.sum()), int(na.sum()), int(kb.sum()), int(nb.sum())
        raw.append((a, b, len(both), sa, ta, sb, tb, odds, stat, p))
    adjusted = holm([r[-1] for r in raw]) if raw else []
    pairs = [RigPair(a, b, m, sa / ta if ta else None, wilson95(sa, ta), sb / tb if tb else None, wilson95(sb, tb),
                     odds, stat, p, q)
             for (a, b, m, sa, ta, sb, tb, odds, stat, p), q in zip(raw, adjusted)]
    warnings = []
    for p in pairs:
        if p.differ:
            warnings.append(
                f"rigs {p.a} and {p.b} differ at the {p.n_configs} configurations they share "
                f"({100 * p.a_rate:.1f} % vs {100 * p.b_rate:.1f} %, Mantel–Haenszel odds ratio "
                f"{'inf' if p.odds_ratio is None or not np.isfinite(p.odds_ratio) else f'{p.odds_ratio:.2f}'}, "
                f"Holm-adjusted p {p.p_holm:.2g}); pool them only with the rig in the model"
            )
    if len(names) < 2:
        warnings.append("only one rig in this run: nothing to compare")
    elif n_shared == 0:
        warnings.append("the rigs share no configuration: their rates cannot be compared")
    return RigComparison(rates, pairs, n_shared, warnings)
