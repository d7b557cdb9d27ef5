"""Every line the newer commands print fits 80 columns at COLUMNS=80 (display width, so a
combining hat counts as nothing)."""

from __future__ import annotations

import unicodedata
from pathlib import Path

import pytest

from helpers import invoke

SMALL = ["--x", "50:70:10", "--z", "120:130:2", "--theta", "0:12:2", "--repeats", "2", "--no-progress"]


def display_width(line: str) -> int:
    return sum(0 if unicodedata.combining(c) else 2 if unicodedata.east_asian_width(c) in "WF" else 1 for c in line)


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("cols")
    for name, seed in (("day1", "1"), ("day2", "2")):
        assert invoke("sweep", *SMALL, "--seed", seed, "--out", root / name).exit_code == 0
    return root


COMMANDS = {
    "fit pooled": ["fit", "{r}/day1", "{r}/day2", "--n-boot", "50"],
    "fit pooled band": ["fit", "{r}/day1", "{r}/day2", "--method", "both", "--n-boot", "50"],
    "fit by run": ["fit", "{r}/day1", "{r}/day2", "--by", "run", "--n-boot", "0"],
    "rates pooled": ["rates", "{r}/day1", "{r}/day2"],
    "rates by run": ["rates", "{r}/day1", "{r}/day2", "--by", "run"],
    "compare": ["compare", "{r}/day1", "{r}/day2", "--n-boot", "100"],
    "compare threshold": ["compare", "{r}/day1", "{r}/day2", "--method", "threshold", "--n-boot", "100"],
}


@pytest.mark.parametrize("args", COMMANDS.values(), ids=COMMANDS.keys())
def test_the_output_fits_80_columns(runs, args) -> None:
    res = invoke(*[a.replace("{r}", str(runs)) for a in args], env={"COLUMNS": "80"})
    assert res.exit_code == 0, res.output
    wide = [line for line in res.stdout.splitlines() + res.stderr.splitlines()
            if display_width(line.replace(str(runs), "runs")) > 80]
    assert not wide, wide
