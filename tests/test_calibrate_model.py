"""`flexflip calibrate-model`: the mechanics model's hand parameters fitted to a run.

The truth is planted: a copy of the paper's rig whose base offset and depth, compliance, flip
energy and noise are moved away from the profile's values generates a dry run through the CLI,
and the fit, started from the unchanged profile, must find the planted values inside its
intervals. The likelihood's probabilities are checked against the simulator's own frequencies.
"""

from __future__ import annotations

import json
import re
import tomllib

import numpy as np
import pytest
from scipy import stats

from helpers import MOCK_PROFILE, PAPER_PROFILE, ROOT, docs_text, flexflip
from make_example_data import PLANTED_HAND as PLANTED

# data/planted_hand.toml: paper_ur10.toml with PLANTED's values, each away from the profile's
# (29, 42.4, 4, 0.6, 1.0, 0.5) by several of the intervals' widths a 9100-trial run gives.
PLANTED_PROFILE = ROOT / "data" / "planted_hand.toml"
# One θ: the fit's maps are made per angle slice, so a run of 24 trials fits in a few seconds.
TINY = ["--x", "40:80:20", "--z", "120:132:4", "--theta", "6", "--repeats", "2"]


@pytest.mark.slow
def test_the_likelihood_gives_the_simulators_own_success_frequencies(tmp_path):
    """P(success) of the fitted model's likelihood against Monte Carlo of MechanicsOutcome.decide."""
    from flexflip_cli.mechanics.calibrate import FITTED, Counts, OutcomeLikelihood
    from flexflip_cli.mechanics.simulator import MechanicsOutcome
    from flexflip_cli.profile import load_profile, mechanics_config

    cfg = mechanics_config(load_profile(PLANTED_PROFILE))
    # Configurations across the band of this hand (its edges too), one trial each for the counts.
    x = np.array([40.0, 50.0, 50.0, 70.0, 70.0, 80.0, 60.0, 60.0])
    z = np.array([128.0, 127.0, 132.0, 124.0, 121.0, 122.0, 126.0, 135.0])
    th = np.array([2.0, 3.0, 0.0, 5.0, 7.0, 9.0, 4.0, 12.0])
    counts = Counts(x, z, th, np.ones(x.size), np.zeros(x.size))
    p = OutcomeLikelihood(cfg, counts).probability({k: getattr(cfg, k) for k in FITTED})
    model, rng, draws = MechanicsOutcome(cfg), np.random.default_rng(11), 800
    freq = np.array([np.mean([model.decide(*c, rng).outcome == "success" for _ in range(draws)])
                     for c in zip(x, z, th)])
    assert 0.1 < p.max() and p.min() < 0.05, p  # the set spans the band and its surroundings
    # Sampling error of the frequencies (4 σ) plus 0.02 for the likelihood's grid of cells and slices.
    tol = 4 * np.sqrt(np.maximum(p * (1 - p), 0.01) / draws) + 0.02
    assert np.all(np.abs(freq - p) <= tol), (p.round(3), freq)


def test_the_planted_profile_holds_the_planted_values():
    from flexflip_cli.profile import load_profile

    prof = load_profile(PLANTED_PROFILE)
    assert prof.outcome_model == "mechanics"
    for key, value in PLANTED.items():
        table = "hand" if key.startswith("base_") else "mechanics"
        assert prof.section(table)[key] == value, key
    # Everything else is the paper's rig.
    paper = tomllib.loads(PAPER_PROFILE.read_text())
    planted = tomllib.loads(PLANTED_PROFILE.read_text())
    for table in ("hand", "mechanics"):
        assert {k: v for k, v in planted[table].items() if k not in PLANTED} == \
            {k: v for k, v in paper[table].items() if k not in PLANTED}
    assert {k: v for k, v in planted.items() if k not in ("hand", "mechanics", "name", "outcome_model")} == \
        {k: v for k, v in paper.items() if k not in ("hand", "mechanics", "name", "outcome_model")}


def readme_block(after: str) -> list[str]:
    """The command lines of the first ```sh block after `after` in the README."""
    text = docs_text()
    block = re.search(r"```sh\n(.*?)```", text[text.index(after):], re.S).group(1)
    return [line.strip() for line in block.splitlines() if line.strip()]


def readme_table(after: str) -> list[list[str]]:
    """The body rows of the first Markdown table after `after` in the README, cells stripped."""
    text = docs_text()
    rows = []
    for line in text[text.index(after):].splitlines():
        if line.startswith("|"):
            rows.append([c.strip() for c in line.strip().strip("|").split("|")])
        elif rows:
            break
    return rows[2:]


def number(cell: str) -> float:
    return float(cell.strip("`").replace("−", "-"))


def run_as_written(lines: list[str], cwd) -> list[str]:
    """Each line through bash in `cwd` (with `flexflip` on the PATH); their standard outputs."""
    import os
    import subprocess
    import sys

    bin_dir = cwd / "bin"
    bin_dir.mkdir(exist_ok=True)
    (bin_dir / "flexflip").write_text(f'#!/bin/sh\nexec "{sys.executable}" -m flexflip_cli "$@"\n')
    (bin_dir / "flexflip").chmod(0o755)
    env = {**os.environ, "PYTHONPATH": str(ROOT), "PATH": f"{bin_dir}{os.pathsep}{os.environ['PATH']}"}
    outputs = []
    for line in lines:
        r = subprocess.run(["bash", "-c", line], cwd=cwd, env=env, capture_output=True, text=True, stdin=subprocess.DEVNULL)
        assert r.returncode == 0, f"{line}\n{r.stderr[-2000:]}"
        outputs.append(r.stdout)
    return outputs


def fresh_checkout(tmp_path):
    import shutil

    for folder in ("data", "hardware_profiles"):
        shutil.copytree(ROOT / folder, tmp_path / folder)
    return tmp_path


def per_x_successes(run_dir) -> tuple[np.ndarray, np.ndarray]:
    """Successes and counted trials per grid x of a run (read with the analysis loader)."""
    from flexflip_cli.analysis.load import counted_trials, load_trials

    g = counted_trials(load_trials(run_dir)).groupby("x_mm")["success"].agg(["sum", "size"])
    return g["sum"].to_numpy(float), g["size"].to_numpy(float)


@pytest.mark.slow
def test_calibrate_model_recovers_planted_hand_parameters_as_the_readme_says(tmp_path):
    """README, Mechanics: the recovery block as written; the planted values inside the intervals."""
    lines = readme_block("Recovery of a planted hand")
    assert len(lines) == 3 and "calibrate-model runs/planted" in lines[1] and "--seed 1" in lines[0]
    cwd = fresh_checkout(tmp_path)
    _, printed, _ = run_as_written(lines, cwd)
    fitted = {}
    for line in printed.splitlines():
        m = re.match(r"^(\w+_(?:mm|n_mm|deg))\s+(\S+)\s+(\S+)\s+(\S+) to (\S+)\s+\((?:wald|profile)\)$", line)
        if m:
            fitted[m.group(1)] = tuple(float(v) for v in m.groups()[1:])
    assert set(fitted) == set(PLANTED), printed
    for key, value in PLANTED.items():
        start, est, lo, hi = fitted[key]
        assert lo <= value <= hi, (key, value, fitted[key])  # the truth is the planted value
        assert lo < est < hi
    # The README's table: the planted and start values as planted, the rest as printed.
    rows = readme_table("Recovery of a planted hand")
    assert [r[0].strip("`") for r in rows] == list(PLANTED)
    for row in rows:
        key = row[0].strip("`")
        start, est, lo, hi = fitted[key]
        assert number(row[1]) == PLANTED[key] and number(row[2]) == start
        lo_q, hi_q = (number(v) for v in row[4].split(" to "))
        for quoted, got in ((number(row[3]), est), (lo_q, lo), (hi_q, hi)):
            assert abs(quoted - got) <= 0.0051, (key, quoted, got)
    text = docs_text()
    ll, ll0 = (float(v) for v in re.search(r"log-likelihood (\S+) \(start (\S+)\)", printed).groups())
    dev, p_boot = (float(v) for v in re.search(r"deviance (\S+) on 1820 configurations, bootstrap p = (\S+) ", printed).groups())
    assert f"Log-likelihood {ll:.2f} (P's values: {ll0:.2f})".replace(" -", " −") in text
    assert f"deviance {dev:.1f} on 1820 configurations, bootstrap\np = {p_boot:.3f}" in text
    assert ll > ll0 + 100 and p_boot > 0.01

    # The written profile: a loadable copy of the paper's, the fitted values marked and recorded.
    from flexflip_cli.profile import load_profile

    out = cwd / "runs" / "calibrated.toml"
    written = out.read_text()
    prof = load_profile(out)
    for key in PLANTED:
        section = prof.section("hand" if key.startswith("base_") else "mechanics")
        assert section[key] == pytest.approx(fitted[key][1], rel=1e-3)
        assert re.search(rf"^{key} = \S+ +# calibrated from runs/planted \(95 % CI", written, flags=re.M), key
    cal = tomllib.loads(written)["calibration"]
    assert cal["run"] == "runs/planted" and cal["n_trials"] == 9100 and cal["log_likelihood"] == pytest.approx(ll, abs=0.01)
    original = tomllib.loads(PAPER_PROFILE.read_text())
    assert {k: v for k, v in tomllib.loads(written).items() if k not in ("hand", "mechanics", "calibration")} == \
        {k: v for k, v in original.items() if k not in ("hand", "mechanics")}

    # Swept again (another seed), the calibrated model reproduces the run's success rates per x:
    # homogeneity of the two runs' rates at each x (χ² over the x with any success).
    k1, n1 = per_x_successes(cwd / "runs" / "planted")
    k2, n2 = per_x_successes(cwd / "runs" / "again")
    assert f"succeeds {int(k2.sum())}/{int(n2.sum())} times against the\nplanted run's {int(k1.sum())}/{int(n1.sum())}" in text
    keep = (k1 + k2) > 0
    chi2 = sum(stats.chi2_contingency(np.array([[a, n - a], [b, m - b]]), correction=False)[0]
               for a, n, b, m in zip(k1[keep], n1[keep], k2[keep], n2[keep]))
    assert stats.chi2.sf(chi2, int(keep.sum())) > 0.001, (k1, k2)


@pytest.mark.slow
def test_the_readme_quotes_both_fits_of_the_mechanics_dry_run_over_seeds(tmp_path):
    """README, Mechanics, "Over seeds": the block as written for each seed of its table."""
    lines = readme_block("**Over seeds.**")
    assert len(lines) == 3 and all(" S " in f" {line} " or "mS" in line for line in lines)
    rows = readme_table("**Over seeds.**")
    assert [r[0] for r in rows] == ["0", "1", "2"]
    cwd = fresh_checkout(tmp_path)

    def law(text: str) -> tuple[float, float]:
        m = re.fullmatch(r"(\S+) z \+ (\S+)", text)
        return number(m.group(1)), number(m.group(2))

    def interval(text: str) -> tuple[float, float]:
        lo, hi = text.replace("–", " to ").split(" to ")
        return number(lo), number(hi)

    for row in rows:
        seed = row[0]
        _, thr, band = run_as_written([line.replace("mS", f"m{seed}").replace(" S ", f" {seed} ") for line in lines], cwd)
        thr, band = json.loads(thr), json.loads(band)
        slope, icpt = law(row[1])
        assert abs(thr["law"]["slope_deg_per_mm"] - slope) <= 0.0005 + 1e-9 and abs(thr["law"]["intercept_deg"] - icpt) <= 0.05 + 1e-9
        assert tuple(thr["x_interval_mm"]) == interval(row[2])
        # No honest interval for the rule: the band model's calibration check rejects the band.
        assert thr["law"]["slope_ci95"] == [None, None] and "does not describe" in thr["law"]["ci_note"]
        assert all(re.search(rf"x = {x}\b", " ".join(thr["checks"]["warnings"])) for x in (40, 80))
        slope, icpt = law(row[3])
        assert abs(band["law"]["slope_deg_per_mm"] - slope) <= 0.0005 + 1e-9 and abs(band["law"]["intercept_deg"] - icpt) <= 0.05 + 1e-9
        lo, hi = interval(row[4])
        got = band["law"]["slope_ci95"]
        assert abs(got[0] - lo) <= 0.0005 + 1e-9 and abs(got[1] - hi) <= 0.0005 + 1e-9 and hi < -0.90
        lo, hi = interval(row[5])
        got = band["law"]["theta_mid_ci95"]
        assert abs(got[0] - lo) <= 0.005 + 1e-9 and abs(got[1] - hi) <= 0.005 + 1e-9
        assert tuple(band["x_interval_mm"]) == interval(row[6])


def _one_line_error(r):
    assert r.returncode == 2, (r.returncode, r.stdout, r.stderr)
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("flexflip: error: "), r.stderr
    assert "Traceback" not in r.stderr
    return lines[0]


@pytest.mark.slow
def test_calibrate_model_bad_input(tmp_path):
    mech = tmp_path / "mech"
    r = flexflip("sweep", "--profile", PAPER_PROFILE, "--dry-run", "--outcome-model", "mechanics", "--out", mech,
                 "--no-progress", *TINY)
    assert r.returncode == 0, r.stderr
    surrogate = tmp_path / "surr"
    assert flexflip("sweep", "--out", surrogate, "--no-progress", *TINY).returncode == 0
    out = tmp_path / "new.toml"

    line = _one_line_error(flexflip("calibrate-model", tmp_path / "nope", "--profile", PAPER_PROFILE, "--out", out))
    assert "nope" in line and not out.exists()
    # A profile without the mechanics tables.
    line = _one_line_error(flexflip("calibrate-model", mech, "--profile", MOCK_PROFILE, "--out", out))
    assert "[hand]" in line and not out.exists()
    # A run whose outcomes came from the mock surrogate: nothing to calibrate the model to.
    line = _one_line_error(flexflip("calibrate-model", surrogate, "--profile", PAPER_PROFILE, "--out", out))
    assert "surrogate" in line and not out.exists()
    # A profile of another strip than the run's.
    other = tmp_path / "g200.toml"
    other.write_text(PAPER_PROFILE.read_text().replace("gsm = 80.0", "gsm = 200.0"))
    line = _one_line_error(flexflip("calibrate-model", mech, "--profile", other, "--out", out))
    assert "strip.gsm" in line and not out.exists()
    # A CSV is not a run directory; an unreadable profile; a bad --n-boot.
    csv = tmp_path / "t.csv"
    csv.write_text("x_mm,z_mm,theta_deg,success\n60,127,6,1\n")
    _one_line_error(flexflip("calibrate-model", csv, "--profile", PAPER_PROFILE, "--out", out))
    _one_line_error(flexflip("calibrate-model", mech, "--profile", tmp_path / "none.toml", "--out", out))
    _one_line_error(flexflip("calibrate-model", mech, "--profile", PAPER_PROFILE, "--out", out, "--n-boot", "5"))
    assert not out.exists()
    # An existing --out is kept as it was; the profile itself is never the output.
    out.write_text("keep me\n")
    line = _one_line_error(flexflip("calibrate-model", mech, "--profile", PAPER_PROFILE, "--out", out))
    assert "--force" in line and out.read_text() == "keep me\n"
    copy = tmp_path / "p.toml"
    copy.write_text(PAPER_PROFILE.read_text())
    _one_line_error(flexflip("calibrate-model", mech, "--profile", copy, "--out", copy, "--force"))
    assert copy.read_text() == PAPER_PROFILE.read_text()
    assert sorted(p.name for p in tmp_path.iterdir() if p.name.startswith(".")) == []  # no temporaries left
    # 24 trials do not pin six parameters: said so (not "converged"), every interval from the
    # profile likelihood, and the copy is not written without --force.
    fresh = tmp_path / "fresh.toml"
    r = flexflip("calibrate-model", mech, "--profile", PAPER_PROFILE, "--out", fresh, "--json", "--n-boot", "200")
    line = _one_line_error(r)
    assert "not identified" in line and "--force" in line and not fresh.exists()
    doc = json.loads(r.stdout)
    assert doc["converged"] is False and doc["written"] is False and doc["unidentified"]
    assert all(name in line for name in doc["unidentified"])
    # With --force the existing file is replaced by the calibrated copy; --json is machine-readable.
    r = flexflip("calibrate-model", mech, "--profile", PAPER_PROFILE, "--out", out, "--force", "--json", "--n-boot", "200")
    assert r.returncode == 0, r.stderr
    assert "Warning" not in r.stderr and "not converge" in r.stderr, r.stderr
    doc = json.loads(r.stdout)
    assert doc["converged"] is False and doc["written"] is True and doc["unidentified"]
    assert all(None not in v for v in doc["ci95"].values()) and set(doc["ci_method_of"].values()) == {"profile"}
    assert set(doc["params"]) == set(doc["ci95"]) == set(PLANTED) and doc["out"] == str(out)
    assert {"deviance", "pearson_x2", "p_deviance_bootstrap", "p_pearson_bootstrap", "n_boot"} <= set(doc["gof"])
    assert doc["n_trials"] == 24 and doc["gof"]["n_boot"] == 200
    assert tomllib.loads(out.read_text())["calibration"]["n_trials"] == 24


class _PlantedLikelihood:
    """A logistic stand-in for the outcome model in which `angle_noise_deg` has no effect: the
    planted truth that the fit must call that parameter unidentified and pin the others."""

    def __init__(self, seed: int) -> None:
        from flexflip_cli.analysis.law import ConfigCounts

        rng = np.random.default_rng(seed)
        self.design = rng.normal(size=(300, 5))
        n = np.full(300, 20.0)
        self.counts = ConfigCounts(np.zeros(300), np.zeros(300), np.zeros(300), n, np.zeros(300))
        self.truth = {"base_offset_mm": 30.0, "base_depth_mm": 41.0, "compliance_mm": 5.0,
                      "flip_energy_n_mm": 1.0, "position_noise_mm": 0.8, "angle_noise_deg": 0.5}
        k = rng.binomial(n.astype(int), self.probability(self.truth)).astype(float)
        self.counts = ConfigCounts(np.zeros(300), np.zeros(300), np.zeros(300), n, k)

    def probability(self, v: dict[str, float]) -> np.ndarray:
        from scipy.special import expit

        u = np.array([(v["base_offset_mm"] - 30.0) / 2.0, (v["base_depth_mm"] - 41.0) / 2.0,
                      np.log(v["compliance_mm"] / 5.0), np.log(v["flip_energy_n_mm"]), np.log(v["position_noise_mm"] / 0.8)])
        return expit(self.design @ u * 0.8 + 0.3 * self.design[:, 0])


def test_an_unidentified_parameter_is_reported_and_the_fit_not_converged():
    from flexflip_cli.mechanics.calibrate import fit_calibration

    lik = _PlantedLikelihood(3)
    start = {"base_offset_mm": 29.0, "base_depth_mm": 42.4, "compliance_mm": 4.0, "flip_energy_n_mm": 0.6,
             "position_noise_mm": 1.0, "angle_noise_deg": 0.5}
    bounds = {"base_offset_mm": (14.0, 44.0), "base_depth_mm": (27.4, 57.4), "compliance_mm": (0.1, 12.0),
              "flip_energy_n_mm": (1e-3, 50.0), "position_noise_mm": (0.05, 4.0), "angle_noise_deg": (0.02, 2.0)}
    cal = fit_calibration(lik, start, n_boot=100, bounds=bounds)
    assert cal.unidentified == ("angle_noise_deg",) and not cal.converged
    assert "angle_noise_deg" in cal.message and cal.ci_method_of["angle_noise_deg"] == "profile"
    # Its profile is flat: the interval runs to both search bounds.
    assert cal.ci95["angle_noise_deg"] == pytest.approx((0.02, 2.0))
    for name, value in lik.truth.items():
        if name != "angle_noise_deg":
            lo, hi = cal.ci95[name]
            assert lo <= value <= hi, (name, lo, hi)


def test_a_fit_that_breaks_numerically_is_one_line_and_writes_nothing(tmp_path, monkeypatch):
    import typer
    from typer.testing import CliRunner

    from flexflip_cli import cli_theory
    from flexflip_cli.mechanics import calibrate as calibrate_module

    mech = tmp_path / "mech"
    r = flexflip("sweep", "--profile", PAPER_PROFILE, "--dry-run", "--outcome-model", "mechanics", "--out", mech,
                 "--no-progress", *TINY)
    assert r.returncode == 0, r.stderr

    def broken(*_args, **_kwargs):
        raise ZeroDivisionError("float division by zero")

    monkeypatch.setattr(calibrate_module, "calibrate", broken)
    app = typer.Typer()
    app.command("calibrate-model")(cli_theory.calibrate_model)
    app.command("noop")(lambda: None)
    out = tmp_path / "p.toml"
    res = CliRunner().invoke(app, ["calibrate-model", str(mech), "--profile", str(PAPER_PROFILE), "--out", str(out)])
    assert res.exit_code == 2, res.output
    assert res.stderr.count("\n") == 1 and "failed numerically" in res.stderr and not out.exists()
