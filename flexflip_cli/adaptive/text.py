"""How an adaptive sweep's decisions read, for the sweep's output, its progress bar and `status`.

Plain text from a decision as the journal keeps it (`Decision.to_json()`): no numpy, so that
`flexflip status` of an adaptive run stays as light as of a grid sweep.
"""

from __future__ import annotations

from typing import Any

TARGETS = ("slope", "theta", "x")


def interval_text(x: list[float] | None) -> str:
    """An x interval as people read it: "50–70 mm", or "none"."""
    return f"{x[0]:g}–{x[1]:g} mm" if x else "none"


def targets_text(decision: dict[str, Any]) -> str:
    """The current 95 % half-widths and P(interval) against their targets, e.g. for a progress bar."""
    law, t = decision.get("law"), decision.get("targets") or {}
    if not law:
        return "slope ±? θ̂ ±? P(x) ?"
    asked = t.get("asked", TARGETS)

    def goal(name: str, key: str) -> str:  # a target the user did not ask for is shown, not aimed at
        return f"/{t.get(key, float('nan')):g}" if name in asked else " (not a target)"

    return (f"slope ±{law['slope_half_width']:.3f}{goal('slope', 'slope')} "
            f"θ̂ ±{law['theta_half_width']:.2f}{goal('theta', 'theta')}° "
            f"P(x) {law['p_interval']:.2f}{goal('x', 'p_interval')}")


def decision_line(decision: dict[str, Any]) -> str:
    """One line per design step: what was chosen, why, and the law with its 95 % intervals."""
    head = f"batch {decision['batch']:>3}: "
    if decision["stop"]:
        head += f"done ({decision['reason']})"
    else:
        head += f"{decision['n_chosen']} trials ({decision['reason']}, chosen in {decision['choose_s']:.2f} s)"
    law = decision.get("law")
    if not law:
        return head
    lo, hi = law["slope_ci95"]
    tlo, thi = law["theta_mid_ci95"]
    x = law["x_interval_in_mm"] if "x_verdicts" in law else law["x_interval_mm"]
    xs = interval_text(x)
    return (f"{head}; after {law['n_trials']} judged: θ̂ = {law['slope_deg_per_mm']:+.3f} z {law['intercept_deg']:+.2f}"
            f", slope [{lo:+.3f}, {hi:+.3f}], θ̂({law['z_mid_mm']:g}) {law['theta_mid_deg']:.2f} [{tlo:.2f}, {thi:.2f}]"
            f", x {xs} (P {law['p_interval']:.2f}{undecided_text(decision)}); {targets_text(decision)}")


def undecided_text(decision: dict[str, Any]) -> str:
    """The grid x still undecided (in or out of the interval), with P(in) and the 90 % range of its
    feasible count over the best x's, e.g. "; undecided 70 mm: P(in) 0.60, count/best 0.62–0.80 vs 0.7",
    and (with verdicts) the x at the cut, e.g. "; at the cut 40 mm (P(in) 0.45)"."""
    law, t = decision.get("law") or {}, decision.get("targets") or {}
    p_target = t.get("p_interval", 0.9)
    fraction = decision.get("x_fraction", 0.7)
    verdicts = {v["x_mm"]: v["verdict"] for v in law.get("x_verdicts", [])}
    parts = [f"{m['x_mm']:g} mm: P(in) {m['p_in']:.2f}, count/best {m['ratio_q05']:.2f}–{m['ratio_q95']:.2f} vs {fraction:g}"
             for m in law.get("x_membership", [])
             if (verdicts.get(m["x_mm"]) == "undecided" if verdicts else 1.0 - p_target < m["p_in"] < p_target)]
    at_cut = [f"{v['x_mm']:g} mm (P(in) {v['p_in']:.2f})" for v in law.get("x_verdicts", []) if v["verdict"] == "at the cut"]
    return (f"; undecided {'; '.join(parts)}" if parts else "") + (f"; at the cut {', '.join(at_cut)}" if at_cut else "")


def verdicts_text(law: dict[str, Any]) -> str:
    """The x interval and what is not decided, e.g. "50–70 mm (P 0.93; at the cut 40 mm; undecided 80 mm)":
    with verdicts the x that are `in`, else the most likely interval, with its probability."""
    verdicts = law.get("x_verdicts")
    if not verdicts:
        return f"{interval_text(law.get('x_interval_mm'))} (P {law['p_interval']:.2f})"
    groups: dict[str, list[float]] = {}
    for v in verdicts:
        groups.setdefault(v["verdict"], []).append(v["x_mm"])
    parts = [f"P {law['p_interval']:.2f}"]
    parts += [f"{name} {', '.join(f'{x:g}' for x in groups[name])} mm" for name in ("at the cut", "undecided") if name in groups]
    return f"{interval_text(law.get('x_interval_in_mm'))} ({'; '.join(parts)})"
