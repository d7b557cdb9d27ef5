import json
import re
import shutil
import subprocess
from pathlib import Path

import pytest

from flexflip_cli.analysis.report import write_report
from tests.synthetic import PlantedBand, make_band_trials, write_run

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")

# Injected into a copy of the page: records script errors and console.error calls, then on
# load writes how many images there are and how many failed to decode.
_CHECK = """<script>
window.__errors = [];
window.addEventListener('error', e => window.__errors.push('error: ' +
  (e.message || (e.target && e.target.src) || 'resource')), true);
const __origError = console.error;
console.error = (...a) => { window.__errors.push('console: ' + a.join(' ')); __origError(...a); };
window.addEventListener('load', () => {
  const imgs = Array.from(document.images);
  const el = document.createElement('pre'); el.id = 'flexflip-check';
  el.textContent = JSON.stringify({images: imgs.length, errors: window.__errors,
    widths: imgs.map(i => (i.complete ? i.naturalWidth : 0))});
  document.body.appendChild(el);
});
</script>"""


def _load_in_chromium(page: Path, tmp_path: Path) -> tuple[dict[str, object], list[str]]:
    """Open a copy of the page with the check script; return its verdict and console lines."""
    checked = page.with_name(page.stem + "_checked.html")
    checked.write_text(page.read_text(encoding="utf-8").replace("<head>", "<head>" + _CHECK, 1),
                       encoding="utf-8")
    proc = subprocess.run(
        [CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic",
         "--no-first-run", "--disable-background-networking", "--disable-component-update",
         "--disable-sync", f"--user-data-dir={tmp_path / 'chrome'}", "--enable-logging=stderr",
         "--v=0", "--virtual-time-budget=5000", "--dump-dom", checked.as_uri()],
        capture_output=True, text=True, timeout=90, check=False)
    match = re.search(r'<pre id="flexflip-check">([^<]*)</pre>', proc.stdout)
    assert match, f"page did not finish loading (exit {proc.returncode}): {proc.stderr[-500:]}"
    verdict = json.loads(match.group(1).replace("&quot;", '"').replace("&amp;", "&"))
    console = [line for line in proc.stderr.splitlines() if ":CONSOLE" in line]
    return verdict, console


@pytest.fixture(scope="module")
def report(tmp_path_factory: pytest.TempPathFactory) -> Path:
    base = tmp_path_factory.mktemp("report")
    run = write_run(base / "run", make_band_trials(3, fault_fraction=0.03),
                    label="Sweep <A> & co")
    return write_report(run, base / "out", n_boot=200)


def test_report_content(report: Path) -> None:
    page = report.read_text(encoding="utf-8")
    for heading in ("Run", "Plan", "Outcomes", "Law", "Recommended configurations", "Figures",
                    "Timing per phase"):
        assert heading in page
    assert "Sweep &lt;A&gt; &amp; co" in page and "<A>" not in page  # escaped
    assert page.count('<img alt="') == 3
    assert "stuck_on_table" in page and "tip_not_pocketed" in page
    assert "threshold (paper)" in page and "band (model posterior)" in page
    assert "localize" in page and "judge" in page


def test_report_timing_gives_the_profiles_time_of_each_phase(tmp_path: Path) -> None:
    from tests.helpers import invoke

    run = tmp_path / "run"
    r = invoke("sweep", "--x", "60:60:10", "--z", "126:128:1", "--theta", "5:6:1", "--repeats", "1", "--out", run)
    assert r.exit_code == 0, r.output
    page = write_report(run, tmp_path / "out", n_boot=0).read_text(encoding="utf-8")
    timing = page[page.index("Timing per phase"):]
    timing = timing[:timing.index("</table>")]
    profile_s = {}
    for row in re.findall(r"<tr>(.*?)</tr>", timing)[1:]:
        cells = re.findall(r"<td[^>]*>(.*?)</td>", row)
        profile_s[cells[0]] = cells[-1]
    timing_table = json.loads((run / "manifest.json").read_text())["profile"]["timing"]
    for phase in ("localize", "fix", "flex", "judge", "reset"):
        assert float(profile_s[phase]) == timing_table[f"{phase}_s"]
    assert profile_s["move"] == "–"  # a move's time depends on the configuration: no single profile value


def test_report_has_no_external_resources(report: Path) -> None:
    page = report.read_text(encoding="utf-8")
    refs = re.findall(r'(?:src|href)\s*=\s*"([^"]*)"', page) + re.findall(r"url\(([^)]*)\)", page)
    assert refs and all(ref.startswith("data:") for ref in refs)
    assert "http://" not in page and "https://" not in page


@pytest.mark.skipif(CHROMIUM is None, reason="headless chromium not installed "
                                             "(apt-get install chromium)")
def test_report_loads_in_headless_chromium(report: Path, tmp_path: Path) -> None:
    verdict, console = _load_in_chromium(report, tmp_path)
    assert verdict["errors"] == [] and console == []
    assert verdict["images"] == 3
    assert all(w > 300 for w in verdict["widths"])


@pytest.mark.skipif(CHROMIUM is None, reason="headless chromium not installed "
                                             "(apt-get install chromium)")
def test_the_browser_check_catches_a_broken_page(tmp_path: Path) -> None:
    bad = tmp_path / "bad.html"
    bad.write_text('<html><head></head><body><img src="data:image/png;base64,AAAA">'
                   '<script>console.error("boom")</script></body></html>')
    verdict, console = _load_in_chromium(bad, tmp_path)
    assert verdict["widths"] == [0]
    assert any("boom" in e for e in verdict["errors"]) and any("boom" in c for c in console)


def test_report_of_a_single_configuration_validation_run(tmp_path: Path) -> None:
    df = make_band_trials(1, PlantedBand(x_mm=(60.0,), z_mm=(122.0,), theta_deg=(10.0,),
                                         repeats=65))
    run = write_run(tmp_path / "val", df, label="Printing paper (80 gsm)")
    page = write_report(run, tmp_path / "out", n_boot=50).read_text(encoding="utf-8")
    assert "not fitted" in page and "Printing paper (80 gsm)" in page
    assert "<img" not in page
