"""The wired-up commands: check against fake devices, validation trials, mechanics dry run."""

import json
import re
import shlex

import pytest

from fakes.listeners import tcp_listener, unused_loopback_host
from fakes.serial_fakes import PtyBridge, pty_bridge
from helpers import PAPER_PROFILE, docs_text, flexflip, interpreter_start, invoke, timed

SMALL = ["--x", "40:80:20", "--z", "120:132:4", "--theta", "0:12:4", "--repeats", "2"]


def rig_profile(tmp_path, host: str, port: str, timeout_s: float = 1.0):
    text = PAPER_PROFILE.read_text()
    text = text.replace('host = "192.168.1.10"         # estimated: your UR10\'s address', f'host = "{host}"')
    text = text.replace("connect_timeout_s = 3.0", f"connect_timeout_s = {timeout_s}")
    text = text.replace('port = "/dev/ttyUSB0"         # estimated: your bridge\'s port', f'port = "{port}"')
    for kind in ("camera", "localizer", "judge"):
        text = re.sub(rf'^{kind} = ".*"$', f'{kind} = "mock"', text, count=1, flags=re.M)
    path = tmp_path / "rig.toml"
    path.write_text(text)
    return path


def _check_start(profile):
    return interpreter_start("flexflip_cli.cli", "flexflip_cli.backends.devices_check", "flexflip_cli.profile",
                             then=f"flexflip_cli.profile.load_profile({str(profile)!r})")


@pytest.mark.parametrize("listener", ["nothing", "silent"])
def test_check_reports_an_unreachable_arm_within_the_timeout(tmp_path, listener):
    # The baseline is the command's own start: the interpreter, the CLI and the checks imported,
    # the profile loaded. The arm's timeout is 1 s (paid only by the silent listener; nothing
    # listening is refused at once).
    with pty_bridge(PtyBridge()) as port:
        if listener == "nothing":
            host = unused_loopback_host()
            profile = rig_profile(tmp_path, host, port)
            with timed(_check_start(profile)) as t:
                r = flexflip("check", "--profile", profile)
        else:
            with tcp_listener("silent") as host:
                profile = rig_profile(tmp_path, host, port)
                with timed(_check_start(profile)) as t:
                    r = flexflip("check", "--profile", profile)
    assert r.returncode == 3, r.stderr
    assert "arm: FAILED" in r.stdout and host in r.stdout  # the report on stdout, every device's lines
    assert "regulators: ok" in r.stdout and "regulators" not in r.stderr
    assert r.stderr.splitlines()[-1] == "flexflip: error: check failed: arm"
    assert [line for line in r.stdout.splitlines() if "FAILED" in line] == r.stderr.splitlines()[:-1]
    assert t.within(1.0 if listener == "silent" else 0.0, baselines=3), t
    assert "regulators: ok" in r.stdout and "itvbridge" in r.stdout


@pytest.mark.parametrize("mode, expect", [("err", "ERR"), ("silent", "timeout")])
def test_check_reports_a_bad_regulator_bridge(tmp_path, mode, expect):
    with pty_bridge(PtyBridge(mode=mode)) as port, tcp_listener("silent") as host:
        r = flexflip("check", "--profile", rig_profile(tmp_path, host, port, timeout_s=0.5))
    assert r.returncode == 3
    assert "regulators: FAILED" in r.stdout and expect in r.stdout
    assert r.stderr.splitlines()[-1].startswith("flexflip: error: check failed: ") and "regulators" in r.stderr


def test_check_on_the_mock_rig_moves_nothing_and_passes():
    r = invoke("check", "--profile", "hardware_profiles/mock.toml")
    assert r.exit_code == 0 and "arm: ok" in r.output


def test_check_without_a_profile_checks_the_built_in_mock_rig_and_names_every_device():
    r = invoke("check")
    assert r.exit_code == 0 and r.stderr == ""
    assert [line.split(":")[0] for line in r.stdout.splitlines()] == ["arm", "regulators", "camera", "localizer", "judge"]
    assert "judge: ok: mock: the surrogate outcome model decides" in r.stdout
    doc = json.loads(invoke("check", "--json", "-p", PAPER_PROFILE.parent / "mock.toml").stdout)
    assert [d["device"] for d in doc] == ["arm", "regulators", "camera", "localizer", "judge"] and all(d["ok"] for d in doc)
    from flexflip_cli.backends.devices_check import _judge_report
    from flexflip_cli.profile import load_profile

    judge = _judge_report(load_profile(PAPER_PROFILE))
    assert judge.render() == ("judge: ok: vision: lifts the hand 5 mm and sees whether the tag rose with it "
                              "(needs the camera and the tag)")


def test_validation_trials_then_table(tmp_path):
    runs = []
    for gsm, label in ((80, "Printing paper (80 gsm)"), (200, "Color Cardboard (200 gsm)")):
        run = tmp_path / f"g{gsm}"
        r = invoke("trials", "--at", "60,127,6.2", "--repeats", 65, "--label", label, "--out", run, "--no-progress", "--seed", gsm)
        assert r.exit_code == 0, r.output
        runs.append(run)
    m = json.loads((runs[0] / "manifest.json").read_text())
    assert m["command"] == "trials" and m["n_trials"] == 65 and m["label"] == "Printing paper (80 gsm)"
    r = invoke("table", *runs)
    assert r.exit_code == 0, r.output
    assert "Printing paper (80 gsm)" in r.output and re.search(r"\d+/65", r.output) and "%" in r.output
    r = invoke("table", *runs, "--json")
    records = json.loads(r.output)
    assert [rec["trials"] for rec in records] == [65, 65]


def test_trials_bad_input(tmp_path):
    r = flexflip("trials", "--at", "60,127", "--label", "x", "--out", tmp_path / "t")
    assert r.returncode == 2 and "--at" in r.stderr and not (tmp_path / "t").exists()


@pytest.mark.slow
def test_mechanics_dry_run_on_the_papers_rig(tmp_path):
    run = tmp_path / "mech"
    r = flexflip("sweep", "--profile", PAPER_PROFILE, "--dry-run", "--outcome-model", "mechanics",
                 "--out", run, "--no-progress", *SMALL)  # fmt: skip
    assert r.returncode == 0, r.stderr
    m = json.loads((run / "manifest.json").read_text())
    assert m["dry_run"] and m["profile"]["outcome_model"] == "mechanics"
    r = flexflip("export", run, "--csv", tmp_path / "m.csv")
    import pandas as pd

    df = pd.read_csv(tmp_path / "m.csv")
    assert set(df.outcome) <= {"success", "failure"} and len(df) == 96
    assert set(df.failure_mode.dropna()) <= {"no_contact", "stuck_on_table", "tip_not_pocketed", "lost_contact"}


def test_report_and_status_of_a_mock_run(tmp_path):
    run = tmp_path / "run"
    assert invoke("sweep", "--out", run, "--no-progress", *SMALL).exit_code == 0
    r = invoke("status", run)
    assert r.exit_code == 0 and "96" in r.output
    r = invoke("report", run, "--out", tmp_path / "rep", "--n-boot", 50)
    assert r.exit_code == 0, r.output
    html = (tmp_path / "rep" / "report.html").read_text()
    assert "data:image/png;base64" in html
    r = invoke("fit", run, "--method", "band", "--json", "--n-boot", 50)
    assert r.exit_code == 0, r.output
    assert {"slope_ci95", "intercept_ci95"} <= set(json.loads(r.output)["law"])


@pytest.mark.slow
def test_the_mechanics_dry_run_of_the_papers_grid_lands_near_the_papers_law(tmp_path):
    """The README's figures for the calibrated paper rig: the band from geometry alone."""
    run = tmp_path / "mech"
    r = flexflip("sweep", "--profile", PAPER_PROFILE, "--dry-run", "--outcome-model", "mechanics",
                 "--out", run, "--no-progress")
    assert r.returncode == 0, r.stderr
    r = flexflip("fit", run, "--json", "--n-boot", "200")
    assert r.returncode == 0, r.stderr
    law = json.loads(r.stdout)["law"]
    assert abs(law["slope_deg_per_mm"] - (-0.90)) < 0.06
    assert abs(law["slope_deg_per_mm"] * 127 + law["intercept_deg"] - (-0.90 * 127 + 120.5)) < 1.0
    assert json.loads(r.stdout)["x_interval_mm"] == [50.0, 70.0]
    assert law["slope_deg_per_mm"] == pytest.approx(-0.928, abs=0.0005)
    assert law["intercept_deg"] == pytest.approx(123.9, abs=0.05)
    # README: no honest interval for the rule, because the band model check rejects this band.
    assert law["slope_ci95"] == [None, None] and "does not describe" in law["ci_note"]
    r = flexflip("fit", run, "--json", "--n-boot", "50", "--method", "band")
    doc = json.loads(r.stdout)
    assert doc["law"]["slope_deg_per_mm"] == pytest.approx(-1.05, abs=0.005)
    assert any("do not match" in w for w in doc["checks"]["warnings"])


def test_the_readmes_validation_rates_of_the_mechanics_dry_run_reproduce(tmp_path):
    """README, Mechanics: its commands as written, for each grammage; the counts it quotes."""
    text = docs_text()
    block = re.search(r"Table II's 78\.5–95\.4 %:\n\n```sh\n(.*?)```", text, re.S).group(1).splitlines()
    quoted = re.search(r"succeed (\d+)/65 \(([\d.]+) %\) at 70 gsm and (\d+)/65 \(([\d.]+) %\) at ([\d, and]+) gsm", text)
    rest = [int(g) for g in re.findall(r"\d+", quoted.group(5))]
    counts = {70: int(quoted.group(1)), **{g: int(quoted.group(3)) for g in rest}}
    assert sorted(counts) == [70, 80, 100, 140, 160, 200]
    trials_line, table_line = block
    for gsm in counts:
        args = shlex.split(trials_line.replace("G", str(gsm)).replace("runs/", f"{tmp_path}/"))[1:]
        r = invoke(*args, "--no-progress")
        assert r.exit_code == 0, r.output
    r = invoke(*shlex.split(table_line.replace("runs/", f"{tmp_path}/"))[1:], "--json")
    assert r.exit_code == 0, r.output
    got = {rec["gsm"]: rec["successes"] for rec in json.loads(r.stdout)}
    assert got == counts
    assert f"{100 * counts[70] / 65:.1f}" == quoted.group(2) and f"{100 * counts[80] / 65:.1f}" == quoted.group(4)
