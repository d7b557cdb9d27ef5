"""Bad input to every command: exit 2, exactly one line on stderr, no traceback, nothing written.

Each case runs the real entry point in a subprocess (a traceback would show there) from a work
directory whose every file (name, size, mtime) is compared before and after.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from helpers import PAPER_PROFILE, flexflip

pytestmark = pytest.mark.slow

SMALL = ["--x", "40:80:20", "--z", "120:132:4", "--theta", "0:12:4", "--repeats", "2", "--no-progress"]


@pytest.fixture(scope="module")
def work(tmp_path_factory) -> Path:
    """A run, a CSV with an infinite coordinate, an existing file and directory, broken inputs."""
    w = tmp_path_factory.mktemp("work")
    r = flexflip("sweep", "--out", w / "run", *SMALL)
    assert r.returncode == 0, r.stderr
    r = flexflip("sweep", "--out", w / "run2", *SMALL, "--x", "40:60:20")  # another grid
    assert r.returncode == 0, r.stderr
    (w / "inf.csv").write_text("x_mm,z_mm,theta_deg,success\n60,127,6,1\n60,inf,6,0\n70,127,5,1\n")
    (w / "ninf.csv").write_text("x_mm,z_mm,theta_deg,success\n60,127,-inf,1\n")
    (w / "existing.txt").write_text("keep me\n")
    (w / "adir").mkdir()
    (w / "binary.toml").write_bytes(bytes(range(256)) * 4)
    paper = PAPER_PROFILE.read_text()
    (w / "reg5.toml").write_text("regulators = 5\n" + paper[paper.index("[strip]"):].replace("[regulators", "[x_regulators"))
    (w / "pngs").mkdir()
    (w / "pngs" / "a.png").write_bytes(b"\x89PNG\r\n\x1a\n" + os.urandom(64))
    (w / "curv.csv").write_text("p_mpa,curvature_per_mm\n0.1,0.01\n0.2,0.02\n0.3,0.03\n")
    return w


CASES = {
    "plan grid over the bound": ["plan", "--x", "0:1000:0.001"],
    "plan repeats over the bound": ["plan", "--repeats", "1000000"],
    "plan step overflowing": ["plan", "--z", "0:1e300:1e-300"],
    "plan negative seed": ["plan", "--seed", "-1"],
    "plan seed above 2**63": ["plan", "--seed", str(2**64)],
    "plan reversed range": ["plan", "--x", "90:30:10"],
    "plan nan range": ["plan", "--theta", "nan:5:1"],
    "sweep grid over the bound": ["sweep", "--out", "new", "--x", "30:90:0.01", "--no-progress"],
    "sweep negative seed": ["sweep", "--out", "new", "--seed", "-1", "--no-progress"],
    "sweep repeats zero": ["sweep", "--out", "new", "--repeats", "0", "--no-progress"],
    "sweep resume not a run": ["sweep", "--resume", "adir", "--no-progress"],
    "sweep resume with a grid": ["sweep", "--resume", "run", "--x", "40:80:20"],
    "sweep onto a run": ["sweep", "--out", "run", "--no-progress"],
    "sweep unknown option": ["sweep", "--out", "new", "--bogus"],
    "sweep unknown order": ["sweep", "--out", "new", "--order", "spiral", "--no-progress"],
    "trials gsm nan": ["trials", "--at", "60,127,6", "--label", "x", "--gsm", "nan", "--out", "new", "--no-progress"],
    "trials gsm inf": ["trials", "--at", "60,127,6", "--label", "x", "--gsm", "inf", "--out", "new", "--no-progress"],
    "trials gsm negative": ["trials", "--at", "60,127,6", "--label", "x", "--gsm", "-80", "--out", "new"],
    "trials repeats over the bound": ["trials", "--at", "60,127,6", "--label", "x", "--repeats", "300000", "--out", "new"],
    "trials at nan": ["trials", "--at", "60,nan,6", "--label", "x", "--out", "new"],
    "trials negative seed": ["trials", "--at", "60,127,6", "--label", "x", "--seed", "-5", "--out", "new"],
    "fit threshold nan": ["fit", "run", "--threshold", "nan"],
    "fit threshold above 1": ["fit", "run", "--threshold", "1.5"],
    "fit x-fraction nan": ["fit", "run", "--x-fraction", "nan"],
    "fit x-fraction zero": ["fit", "run", "--x-fraction", "0"],
    "fit n-boot negative": ["fit", "run", "--n-boot", "-5"],
    "fit n-boot over the bound": ["fit", "run", "--n-boot", "100000000"],
    "fit negative seed": ["fit", "run", "--seed", "-1"],
    "fit inf coordinate in a CSV": ["fit", "inf.csv"],
    "fit -inf coordinate in a CSV": ["fit", "ninf.csv", "--json"],
    "fit plot onto an existing file": ["fit", "run", "--plot", "existing.txt", "--n-boot", "10"],
    "fit no such run": ["fit", "nothing-here"],
    "fit pooling two grids": ["fit", "run", "run2", "--plot", "figs.png"],
    "fit pooling a run twice": ["fit", "run", "run"],
    "fit by run of one run": ["fit", "run", "--by", "run"],
    "fit by an unknown": ["fit", "run", "run2", "--by", "day"],
    "rates pooling two grids": ["rates", "run", "run2", "--csv"],
    "report pooling two grids": ["report", "run", "run2", "--out", "rep.html", "--n-boot", "10"],
    "report by run onto a page": ["report", "run", "run2", "--by", "run", "--out", "rep.html"],
    "compare two grids": ["compare", "run", "run2"],
    "compare a run with itself": ["compare", "run", "run"],
    "compare no such run": ["compare", "run", "nothing-here"],
    "compare unknown method": ["compare", "run", "run", "--method", "both"],
    "compare without run b": ["compare", "run"],
    "report onto an existing file": ["report", "run", "--out", "existing.txt", "--n-boot", "10"],
    "report n-boot negative": ["report", "run", "--out", "rep", "--n-boot", "-5"],
    "export into a directory": ["export", "run", "--csv", "adir"],
    "export onto an existing file": ["export", "run", "--csv", "existing.txt"],
    "export without an output": ["export", "run"],
    "tag size inf": ["tag", "--id", "0", "--size-mm", "inf", "--out", "t.png"],
    "tag size nan": ["tag", "--id", "0", "--size-mm", "nan", "--out", "t.png"],
    "tag size 1e-9": ["tag", "--id", "0", "--size-mm", "1e-9", "--out", "t.png"],
    "tag size 1e9": ["tag", "--id", "0", "--size-mm", "1e9", "--out", "t.png"],
    "tag onto a directory": ["tag", "--id", "0", "--size-mm", "30", "--out", "adir"],
    "tag dpi nan": ["tag", "--id", "0", "--size-mm", "30", "--dpi", "nan", "--out", "t.png"],
    "tag id negative": ["tag", "--id", "-1", "--size-mm", "30", "--out", "t.png"],
    "theory map out a directory": ["theory", "map", "--nx", "5", "--nz", "5", "--out", "adir"],
    "theory map too many points": ["theory", "map", "--nx", "100000", "--nz", "5", "--out", "m.csv"],
    "theory point nan": ["theory", "point", "--x", "nan", "--z", "0.1"],
    "theory paths binary profile": ["theory", "paths", "--profile", "binary.toml"],
    "theory paths regulators = 5": ["theory", "paths", "--profile", "reg5.toml"],
    "theory paths x nan": ["theory", "paths", "--profile", str(PAPER_PROFILE), "--x-mm", "nan"],
    "calibrate-finger unreadable png": ["calibrate-finger", "--images", "pngs", "--pressures", "0.1"],
    "calibrate-finger mm-per-px nan": ["calibrate-finger", "--csv", "curv.csv", "--mm-per-px", "nan"],
    "calibrate-finger out a directory": ["calibrate-finger", "--csv", "curv.csv", "--out", "adir"],
    "calibrate-finger binary csv": ["calibrate-finger", "--csv", "binary.toml"],
    "check binary profile": ["check", "--profile", "binary.toml"],
    "status not a run": ["status", "adir"],
    "table no such run": ["table", "nothing-here"],
    "locate no such image": ["locate", "--image", "nothing.png", "--profile", str(PAPER_PROFILE)],
}


def snapshot(root: Path) -> dict[str, tuple[int, int]]:
    # A reader of a WAL journal maps SQLite's own index files (-shm, -wal) beside it: not a file
    # flexflip writes, and left out; the journal itself and every other file are compared.
    return {str(p.relative_to(root)): (p.stat().st_size, p.stat().st_mtime_ns) for p in root.rglob("*")
            if not p.name.endswith(("-shm", "-wal")) and p not in (root / "run", root / "run2")}


@pytest.mark.parametrize("args", CASES.values(), ids=CASES.keys())
def test_bad_input_is_one_line_exit_2_and_writes_nothing(work, args):
    before = snapshot(work)
    r = flexflip(*args, cwd=work)
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2, (r.returncode, r.stderr)
    assert len(lines) == 1 and lines[0].startswith("flexflip: error: "), r.stderr
    assert "Traceback" not in r.stderr + r.stdout
    assert snapshot(work) == before


def test_the_bounds_are_said_with_the_count(work):
    """The bounds README's exit-code table quotes, each in the message with the count refused."""
    said = {
        ("plan", "--x", "30:90:0.01", "--z", "116:135:0.1"): ("74,502,415 trials", "200,000 trials per run"),
        ("fit", "run", "--n-boot", "50000"): ("50000", "between 0 and 10000"),
        ("tag", "--id", "0", "--size-mm", "2000", "--out", "t.png"): ("2000", "between 1 and 1000 mm"),
        ("theory", "map", "--nx", "3000", "--out", "m.csv"): ("3000", "between 2 and 2001"),
        ("plan", "--seed", "-1"): ("-1", "from 0 to 9223372036854775807"),
    }
    for args, parts in said.items():
        r = flexflip(*args, cwd=work)
        assert r.returncode == 2 and all(part in r.stderr for part in parts), (args, r.stderr)
