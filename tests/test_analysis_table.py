import json

import pytest
import numpy as np
import pandas as pd

from flexflip_cli.analysis.table import format_table, table_records, table_rows

PAPER_TABLE_II = [("Writing Paper (70 gsm)", 51), ("Printing paper (80 gsm)", 56),
                  ("Laid Paper (100 gsm)", 58), ("Texture Paper (140 gsm)", 62),
                  ("Kraft Paper (160 gsm)", 59), ("Color Cardboard (200 gsm)", 61)]


def _validation_run(successes: int, trials: int = 65, faults: int = 3) -> pd.DataFrame:
    rng = np.random.default_rng(successes)
    ok = np.zeros(trials)
    ok[rng.choice(trials, successes, replace=False)] = 1.0
    outcome = np.where(ok == 1.0, "success", "failure").tolist() + ["fault"] * faults
    return pd.DataFrame({"x_mm": 60.0, "z_mm": 122.0, "theta_deg": 10.7,
                         "outcome": outcome, "success": list(ok) + [np.nan] * faults})


def test_table_reproduces_the_paper_layout() -> None:
    rows = table_rows([(label, _validation_run(k)) for label, k in PAPER_TABLE_II])
    text = format_table(rows).splitlines()
    assert text[0].split("  ")[0] == "Type of paper"
    assert set(text[1]) == {"-"}
    body = text[2:]
    assert len(body) == 6
    printing = body[1].split()
    assert " ".join(printing[:4]) == "Printing paper (80 gsm)"
    assert printing[4:] == ["56/65", "86.2", "%", "[75.7,", "92.5]"]
    rates = [line.split("/65")[1].split()[0] for line in body]
    # The paper prints 90.7 % for 59/65 (= 90.77 %); rounding gives 90.8.
    assert rates == ["78.5", "86.2", "89.2", "95.4", "90.8", "93.8"]
    # Columns line up: every row's "/65" sits at the same column.
    assert len({line.index("/65") for line in body}) == 1


def test_table_records_count_only_success_and_failure() -> None:
    records = table_records(table_rows([("Kraft Paper (160 gsm)", _validation_run(59))]))
    assert records[0]["successes"] == 59 and records[0]["trials"] == 65
    lo, hi = records[0]["rate_ci95"]
    assert lo < 59 / 65 < hi


def test_empty_run_row() -> None:
    empty = pd.DataFrame({"x_mm": [60.0], "z_mm": [122.0], "theta_deg": [10.0],
                          "outcome": ["fault"], "success": [np.nan]})
    rows = table_rows([("nothing", empty)])
    assert rows[0].cells()[1:] == ("0/0", "–", "–")
    assert table_records(rows)[0]["rate"] is None


def _wilson(k: int, n: int, z: float = 1.959963984540054) -> tuple[float, float]:
    """Wilson score interval, written out here (the reference for the table's paper column)."""
    p = k / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z / (1 + z * z / n) * (p * (1 - p) / n + z * z / (4 * n * n)) ** 0.5
    return centre - half, centre + half


@pytest.mark.parametrize(("gsm", "paper"), [(80.0, (56, 65)), (200.0, (61, 65)), (90.0, None)])
def test_table_paper_puts_the_papers_row_beside_each_run(tmp_path, gsm, paper) -> None:
    import json as _json

    from helpers import PAPER_PROFILE, invoke

    run = tmp_path / "v"
    r = invoke("trials", "--at", "60,127,6.2", "--repeats", "12", "--gsm", gsm, "--label", f"{gsm:g} gsm",
               "--profile", PAPER_PROFILE, "--dry-run", "--outcome-model", "mechanics", "--out", run)
    assert r.exit_code == 0, r.output
    r = invoke("table", run, "--paper", "--json")
    assert r.exit_code == 0, r.output
    (rec,) = _json.loads(r.stdout)
    assert rec["gsm"] == gsm and rec["trials"] == 12
    if paper is None:
        assert rec["paper"] is None
    else:
        k, n = paper
        assert (rec["paper"]["successes"], rec["paper"]["trials"]) == (k, n)
        assert rec["paper"]["rate_ci95"] == pytest.approx(list(_wilson(k, n)), abs=1e-12)
    text = invoke("table", run, "--paper", env={"COLUMNS": "200"}).stdout
    assert "Paper's Table II" in text and ((f"{paper[0]}/{paper[1]}" in text) if paper else "–" in text)


def test_table_paper_sets_each_run_beside_its_own_papers_row_and_says_which(tmp_path) -> None:
    """The tour's lines: the default (mock) profile's strip.gsm is 80, whatever the label says."""
    import json as _json

    from helpers import PAPER_PROFILE, invoke

    runs = {}
    for name, label, extra in (
        ("v70", "Writing paper (70 gsm)", ["--seed", "70"]),
        ("v80", "Printing paper (80 gsm)", []),
        ("m70", "Writing paper (70 gsm)", ["--gsm", "70", "--profile", PAPER_PROFILE, "--dry-run",
                                           "--outcome-model", "mechanics"]),
        ("plain", "Validation", []),
    ):
        runs[name] = tmp_path / name
        r = invoke("trials", "--at", "60,127,6.2", "--repeats", "6", "--label", label, *extra, "--out", runs[name])
        assert r.exit_code == 0, r.output
    r = invoke("table", *runs.values(), "--paper", "--json")
    assert r.exit_code == 0, r.output
    rec = dict(zip(runs, _json.loads(r.stdout)))
    # Label and profile disagree: which paper was tested is not known, so no row is set beside it.
    assert rec["v70"]["paper"] is None and rec["v70"]["gsm"] is None
    assert "label 70 gsm ≠ profile's strip.gsm 80" in rec["v70"]["paper_match"]["note"]
    assert (rec["v80"]["paper"]["label"], rec["v80"]["paper"]["successes"]) == ("Printing paper (80 gsm)", 56)
    assert rec["v80"]["paper_match"]["by"] == "label and strip.gsm"
    assert (rec["m70"]["paper"]["label"], rec["m70"]["paper"]["successes"]) == ("Writing Paper (70 gsm)", 51)
    assert (rec["plain"]["paper"]["successes"], rec["plain"]["paper_match"]["by"]) == (56, "strip.gsm")
    text = invoke("table", *runs.values(), "--paper", env={"COLUMNS": "200"}).stdout.splitlines()
    v70, v80, m70, plain = text[2:6]
    assert v70.split()[-2:] == ["–", "–"] and "56/65 = 86.2 %" in v80 and "56/65 = 86.2 %" in plain
    assert "51/65 = 78.5 %" in m70
    # In 80 columns the paper's row stacks under each run's, in the same columns.
    narrow = invoke("table", *runs.values(), "--paper", env={"COLUMNS": "80"}).stdout.splitlines()
    assert max(len(line) for line in narrow[:10]) <= 80 and narrow[2].startswith("Writing paper (70 gsm)")
    assert narrow[3].split() == ["Table", "II", "–"] and narrow[5].split()[2:] == ["56/65", "86.2", "%", "[75.7,", "92.5]"]
    counts = narrow[4].split()[4]  # right-aligned: the counts end in the same column
    assert narrow[5].index("56/65") + len("56/65") == narrow[4].index(f" {counts} ") + 1 + len(counts)
    assert narrow[10:] == text[6:]  # the same lines below the table
    assert "outcomes of Writing paper (70 gsm): mock surrogate" in text
    assert "outcomes of Writing paper (70 gsm): mechanics dry run" in text
    assert "paper's rows: Jiang et al., Table II (measured), by grammage:" in text
    assert "  Writing paper (70 gsm): none (label 70 gsm ≠ profile's strip.gsm 80)" in text
    assert "  Printing paper (80 gsm): Printing paper (80 gsm), by label and strip.gsm" in text
    assert "  Writing paper (70 gsm): Writing Paper (70 gsm), by label and strip.gsm" in text
    assert "  Validation: Printing paper (80 gsm), by strip.gsm" in text


def test_table_of_a_grid_run_is_refused_unless_pooled(tmp_path) -> None:
    from helpers import invoke

    run = tmp_path / "grid"
    r = invoke("sweep", "--x", "50:60:10", "--z", "126:127:1", "--theta", "5:6:1", "--repeats", "2", "--out", run)
    assert r.exit_code == 0, r.output
    r = invoke("table", run)
    assert r.exit_code == 2 and r.stdout == ""
    assert r.stderr.count("\n") == 1 and "holds 8 configurations" in r.stderr and "--pool" in r.stderr
    r = invoke("table", run, "--pool", "--json")
    assert r.exit_code == 0, r.output
    (rec,) = json.loads(r.stdout)
    assert rec["trials"] == 16 and "one row pooling 8 configurations" in r.stderr
