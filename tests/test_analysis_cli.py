import io
import json
from pathlib import Path

import pandas as pd
import pytest
import typer
from typer.testing import CliRunner

from flexflip_cli import cli_analysis
from tests.synthetic import PlantedBand, make_band_trials, write_run

app = typer.Typer()
for command in (cli_analysis.fit, cli_analysis.rates, cli_analysis.report, cli_analysis.table,
                cli_analysis.status):
    app.command()(command)
runner = CliRunner()


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_run(tmp_path_factory.mktemp("cli") / "run", make_band_trials(2))


@pytest.mark.slow
def test_fit_both_methods_json_and_plot(run_dir: Path, tmp_path: Path) -> None:
    docs = {}
    for method in ("threshold", "band"):
        res = runner.invoke(app, ["fit", str(run_dir), "--method", method, "--json",
                                  "--n-boot", "100", "--plot", str(tmp_path / method)])
        assert res.exit_code == 0, res.output
        docs[method] = json.loads(res.stdout)
        assert len(list((tmp_path / method).glob("*.png"))) == 3
    # The band model adds its model and what it says of every x; nothing of the law's layout changes.
    assert set(docs["threshold"]) | {"model", "x_rule", "x_tolerance", "x_verdicts", "x_interval_most_likely_mm",
                                     "p_x_interval_most_likely"} == set(docs["band"])
    assert set(docs["threshold"]["law"]) == set(docs["band"]["law"])
    assert docs["band"]["law"]["slope_ci95"][0] < -0.9 < docs["band"]["law"]["slope_ci95"][1]


@pytest.mark.slow
def test_fit_plot_a_file_name_writes_fig5_there_and_the_rest_beside_it(run_dir: Path, tmp_path: Path) -> None:
    from tests.figure_checks import png_size_px

    res = runner.invoke(app, ["fit", str(run_dir), "--n-boot", "0", "--plot", str(tmp_path / "fig5.png")])
    assert res.exit_code == 0, res.output
    assert (tmp_path / "fig5.png").is_file() and (tmp_path / "fig5.svg").is_file()  # files, not a directory
    assert min(png_size_px(tmp_path / "fig5.png")) > 100
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(
        f"{stem}.{fmt}" for stem in ("fig5", "rate_per_x", "feasible_per_x") for fmt in ("png", "svg"))
    assert f"wrote {tmp_path / 'fig5.png'}" in res.stdout
    # Run again: the figures are replaced, as `theory --plot` replaces its file.
    assert runner.invoke(app, ["fit", str(run_dir), "--n-boot", "0", "--plot", str(tmp_path / "fig5.png")]).exit_code == 0
    res = runner.invoke(app, ["fit", str(run_dir), "--n-boot", "0", "--plot", str(tmp_path / "no" / "fig5.png")])
    assert res.exit_code == 2 and "directory" in res.stderr and not (tmp_path / "no").exists()


@pytest.mark.parametrize("args", [
    ["fit", "/nonexistent/run"], ["fit", "{run}", "--method", "magic"],
    ["fit", "{run}", "--threshold", "2"], ["report", "/nonexistent", "--out", "{tmp}/o"],
    ["table", "/nonexistent.csv"], ["status", "{tmp}"],
    ["fit", "{run}", "--threshold", "nan"], ["fit", "{run}", "--x-fraction", "nan"],
    ["fit", "{run}", "--n-boot", "-5"], ["fit", "{run}", "--n-boot", "1000000000"],
    ["fit", "{run}", "--method", "both", "--threshold", "0"],
    ["rates", "/nonexistent/run"], ["rates", "{run}", "--json", "--csv"],
    ["report", "{run}", "--out", "{tmp}/o", "--n-boot", "-1"],
])
def test_bad_input_is_one_line_exit_2_nothing_written(args: list[str], run_dir: Path,
                                                      tmp_path: Path) -> None:
    args = [a.format(run=run_dir, tmp=tmp_path) for a in args]
    res = runner.invoke(app, args)
    assert res.exit_code == 2
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("flexflip: error: ")
    assert "Traceback" not in res.output
    assert not (tmp_path / "o").exists()


def test_report_command(run_dir: Path, tmp_path: Path) -> None:
    res = runner.invoke(app, ["report", str(run_dir), "--out", str(tmp_path / "rep"),
                              "--n-boot", "50"])
    assert res.exit_code == 0, res.output
    assert (tmp_path / "rep" / "report.html").stat().st_size > 10000


@pytest.mark.slow
def test_report_out_a_page_name_writes_that_page(run_dir: Path, tmp_path: Path) -> None:
    out = tmp_path / "pages" / "report.html"
    (tmp_path / "pages").mkdir()
    res = runner.invoke(app, ["report", str(run_dir), "-o", str(out), "--n-boot", "0"])
    assert res.exit_code == 0, res.output
    assert out.is_file() and res.stdout.strip() == f"wrote {out}"
    page = out.read_text(encoding="utf-8")
    assert page.startswith("<!DOCTYPE html>") and page.count('src="data:image/png;base64,') >= 3
    assert sorted(p.name for p in out.parent.iterdir()) == ["report.html"]  # the page alone, nothing left aside
    # Run again: the page is replaced, as report.html in a directory is.
    assert runner.invoke(app, ["report", str(run_dir), "--out", str(out), "--n-boot", "0"]).exit_code == 0
    assert sorted(p.name for p in out.parent.iterdir()) == ["report.html"]
    # A directory that happens to be named *.html keeps the old meaning.
    (tmp_path / "old.html").mkdir()
    assert runner.invoke(app, ["report", str(run_dir), "--out", str(tmp_path / "old.html"), "--n-boot", "0"]).exit_code == 0
    assert (tmp_path / "old.html" / "report.html").is_file()


def test_table_command_uses_labels(tmp_path: Path) -> None:
    runs = []
    for i, label in enumerate(("Writing Paper (70 gsm)", "Kraft Paper (160 gsm)")):
        df = make_band_trials(i, PlantedBand(x_mm=(60.0,), z_mm=(122.0,), theta_deg=(10.0,),
                                             repeats=65))
        runs.append(str(write_run(tmp_path / f"v{i}", df, label=label)))
    csv = tmp_path / "extra.csv"
    make_band_trials(9, PlantedBand(x_mm=(60.0,), z_mm=(122.0,), theta_deg=(10.0,),
                                    repeats=20)).to_csv(csv, index=False)
    res = runner.invoke(app, ["table", *runs, str(csv)])
    assert res.exit_code == 0, res.output
    lines = res.stdout.splitlines()
    assert lines[0].startswith("Type of paper") and len(lines) == 5 + 3
    assert lines[5] == "outcomes of Writing Paper (70 gsm): mock surrogate"
    assert lines[7].startswith("outcomes of extra: unknown")
    assert lines[2].startswith("Writing Paper (70 gsm)") and "/65" in lines[2]
    assert lines[4].startswith("extra") and "/20" in lines[4]
    res = runner.invoke(app, ["table", "--json", *runs])
    assert [r["trials"] for r in json.loads(res.stdout)] == [65, 65]
    assert {r["source"] for r in json.loads(res.stdout)} == {"mock surrogate"}


def test_status_command_and_watch(tmp_path: Path) -> None:
    run = write_run(tmp_path / "live", make_band_trials(0).head(50), done=20, status="running")
    res = runner.invoke(app, ["status", str(run)])
    assert res.exit_code == 0 and "20/50 trials (40.0 %)" in res.stdout
    res = runner.invoke(app, ["status", str(run), "--watch", "--interval-s", "0.01",
                              "--max-updates", "3"])
    assert res.exit_code == 0 and res.stdout.count("20/50 trials") == 3


def test_fit_both_prints_the_methods_side_by_side_with_checks_and_source(run_dir: Path) -> None:
    res = runner.invoke(app, ["fit", str(run_dir), "--method", "both", "--n-boot", "100"])
    assert res.exit_code == 0, res.output
    out = res.stdout
    assert out.splitlines()[0] == "source   mock surrogate"
    assert "method   threshold" in out and "method   band" in out
    assert "threshold" in out and "slope (deg/mm)" in out and "checks   calibration per x" in out
    res = runner.invoke(app, ["fit", str(run_dir), "--method", "both", "--json", "--n-boot", "100"])
    doc = json.loads(res.stdout)
    assert doc["method"] == "both" and doc["source"] == "mock surrogate"
    assert doc["threshold"]["method"] == "threshold" and doc["band"]["method"] == "band"
    assert doc["band"]["model"]["floor_identified"] in (True, False)
    checks = doc["checks"]
    assert {c["x_mm"] for c in checks["band_model"]["calibration_per_x"]} == \
        {30.0, 40.0, 50.0, 60.0, 70.0, 80.0, 90.0}
    assert {s["term"] for s in checks["band_model"]["shape"]} == {"skew", "curvature", "peak_z"}
    assert isinstance(checks["warnings"], list)


def test_rates_json_and_csv_match_the_trials(run_dir: Path, tmp_path: Path) -> None:
    res = runner.invoke(app, ["rates", str(run_dir), "--json"])
    assert res.exit_code == 0, res.output
    doc = json.loads(res.stdout)
    assert doc["source"] == "mock surrogate"
    rows = doc["configurations"]
    df = make_band_trials(2)
    assert len(rows) == df.groupby(["x_mm", "z_mm", "theta_deg"]).ngroups
    some = next(r for r in rows if r["x_mm"] == 60 and r["z_mm"] == 127 and r["theta_deg"] == 6)
    sel = df[(df.x_mm == 60) & (df.z_mm == 127) & (df.theta_deg == 6)]
    assert (some["n"], some["successes"]) == (len(sel), int(sel.success.sum()))
    assert some["wilson_low"] <= some["rate"] <= some["wilson_high"]
    res = runner.invoke(app, ["rates", str(run_dir), "--csv"])
    lines = res.stdout.splitlines()
    assert lines[0] == "x_mm,z_mm,theta_deg,n,successes,rate,wilson_low,wilson_high,outcome_source"
    assert len(lines) == 1 + len(rows)
    # What `rates RUN --csv > r.csv` gives pandas: the table, each row saying where it came from.
    read = pd.read_csv(io.StringIO(res.stdout))
    assert list(read.columns[:5]) == ["x_mm", "z_mm", "theta_deg", "n", "successes"]
    assert len(read) == len(rows) and set(read["outcome_source"]) == {"mock surrogate"}
    again = read[(read.x_mm == 60) & (read.z_mm == 127) & (read.theta_deg == 6)].iloc[0]
    assert (again["n"], again["successes"]) == (some["n"], some["successes"])


def test_rates_pools_runs_of_one_grid_and_profile_and_refuses_others(tmp_path: Path) -> None:
    from tests.helpers import PAPER_PROFILE, invoke

    grid = ["--x", "50:60:10", "--z", "126:127:1", "--theta", "5:6:1", "--repeats", "2", "--no-progress"]
    for name, extra in (("day1", ["--seed", "1"]), ("day2", ["--seed", "2"]), ("wider", ["--z", "126:128:1"]),
                        ("dry", ["--profile", str(PAPER_PROFILE), "--dry-run"])):
        assert invoke("sweep", *grid, *extra, "--out", tmp_path / name).exit_code == 0
    one, two = (json.loads(invoke("rates", tmp_path / d, "--json").stdout)["configurations"] for d in ("day1", "day2"))
    res = invoke("rates", tmp_path / "day1", tmp_path / "day2", "--json")
    assert res.exit_code == 0, res.output
    pooled = json.loads(res.stdout)["configurations"]
    key = lambda r: (r["x_mm"], r["z_mm"], r["theta_deg"])  # noqa: E731
    by_a, by_b = {key(r): r for r in one}, {key(r): r for r in two}
    assert len(pooled) == len(one) == 8
    for r in pooled:
        assert r["n"] == by_a[key(r)]["n"] + by_b[key(r)]["n"]
        assert r["successes"] == by_a[key(r)]["successes"] + by_b[key(r)]["successes"]
    per_run = json.loads(invoke("rates", tmp_path / "day1", tmp_path / "day2", "--by", "run", "--json").stdout)
    assert [r["run"] for r in per_run["configurations"]] == [str(tmp_path / "day1")] * 8 + [str(tmp_path / "day2")] * 8
    assert [r["n"] for r in per_run["configurations"]][:8] == [by_a[key(r)]["n"] for r in one]
    for other, why in (("wider", "another grid"), ("dry", "another profile"), ("day1", "given twice")):
        res = invoke("rates", tmp_path / "day1", tmp_path / other)
        assert res.exit_code == 2 and res.stderr.count("\n") == 1 and why in res.stderr, res.stderr
    res = invoke("rates", tmp_path / "day1", "--by", "run")
    assert res.exit_code == 2 and "several run directories" in res.stderr
