"""Storage faults and damaged run files: one line, a documented exit code, committed rows kept.

Two kinds of fault are used. Real ones: the command runs in a process with a file-size limit
(RLIMIT_FSIZE), so the kernel refuses its writes (EFBIG; SQLite reports a disk I/O error) exactly
where a full disk would; no mount permission is needed. Injected ones, for the exact errors a
full or read-only disk gives (ENOSPC, EROFS, "database or disk is full"): the OS call at the
boundary (os.open, Figure.savefig, a journal INSERT) is replaced in the child process before the
real entry point runs.
"""

from __future__ import annotations

import json
import os
import resource
import sqlite3
import subprocess
import sys
from pathlib import Path

import pytest

from helpers import ROOT, flexflip

pytestmark = pytest.mark.slow

SMALL = ["--x", "30:90:10", "--z", "116:135:1", "--theta", "0:12:4", "--repeats", "1", "--no-progress"]
N_SMALL = 7 * 20 * 4


def cli(*args: object, fsize: int | None = None, inject: str = "") -> subprocess.CompletedProcess:
    """The real entry point in a child, optionally under a file-size limit or with an injection."""
    code = f"{inject}\nfrom flexflip_cli.cli import main\nmain({[str(a) for a in args]!r})"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}

    def limit() -> None:
        if fsize is not None:
            resource.setrlimit(resource.RLIMIT_FSIZE, (fsize, fsize))

    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, preexec_fn=limit)


def one_line(r: subprocess.CompletedProcess, code: int) -> str:
    errors = [line for line in r.stderr.splitlines() if line.startswith("flexflip: error: ")]
    assert r.returncode == code and len(errors) == 1 and "Traceback" not in r.stderr, r.stderr
    assert r.stderr.strip().splitlines()[-1] == errors[0], r.stderr
    return errors[0]


def rows(run: Path) -> list[tuple]:
    conn = sqlite3.connect(f"file:{run / 'trials.sqlite'}?mode=ro", uri=True)
    try:
        assert conn.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
        return conn.execute("SELECT * FROM trials ORDER BY trial_index").fetchall()
    finally:
        conn.close()


def test_a_full_disk_at_creation_writes_nothing(tmp_path):
    r = cli("sweep", "--out", tmp_path / "run", "--no-progress", fsize=64 * 1024)  # the paper's 9100-trial plan
    assert "cannot" in one_line(r, 4)
    assert list(tmp_path.iterdir()) == []


def test_a_full_disk_mid_sweep_keeps_the_committed_rows_and_the_run_resumes(tmp_path):
    run = tmp_path / "run"
    r = cli("sweep", "--out", run, *SMALL, fsize=700 * 1024)
    assert "committed trials are kept" in one_line(r, 4)
    kept = rows(run)
    assert 0 < len(kept) < N_SMALL
    r = flexflip("sweep", "--resume", run, "--no-progress")
    assert r.returncode == 0, r.stderr
    after = rows(run)
    assert after[: len(kept)] == kept and len(after) == N_SMALL


INJECT_DISK_FULL = """
import sqlite3, types
from flexflip_cli import store
class FullDisk(sqlite3.Connection):
    inserts = 0
    def execute(self, sql, *args):
        if sql.startswith("INSERT INTO trials"):
            FullDisk.inserts += 1
            if FullDisk.inserts > 25:
                raise sqlite3.OperationalError("database or disk is full")
        return super().execute(sql, *args)
store.sqlite3 = types.SimpleNamespace(**{k: getattr(sqlite3, k) for k in dir(sqlite3) if not k.startswith("__")})
store.sqlite3.connect = lambda *a, **k: sqlite3.connect(*a, factory=FullDisk, **k)
"""


def test_database_or_disk_is_full_mid_sweep_is_one_line_and_exit_4(tmp_path):
    run = tmp_path / "run"
    r = cli("sweep", "--out", run, *SMALL, inject=INJECT_DISK_FULL)
    assert "the disk is full" in one_line(r, 4)
    assert len(rows(run)) == 25
    r = flexflip("sweep", "--resume", run, "--no-progress")
    assert r.returncode == 0, r.stderr
    assert len(rows(run)) == N_SMALL


INJECT_READ_ONLY = """
import errno, os
from flexflip_cli import store
_real = os.open
def ro_open(path, flags, *a, **k):
    if flags & (os.O_RDWR | os.O_WRONLY | os.O_CREAT):
        raise OSError(errno.EROFS, "Read-only file system", str(path))
    return _real(path, flags, *a, **k)
store.os.open = ro_open
"""


def test_resume_on_a_read_only_run_is_one_line(tmp_path):
    run = tmp_path / "run"
    r = flexflip("sweep", "--out", run, *SMALL[:-1], "--no-progress", "--repeats", "1")
    assert r.returncode == 0
    before = rows(run)
    r = cli("sweep", "--resume", run, "--no-progress", inject=INJECT_READ_ONLY.replace("store.os.open", "os.open"))
    assert "read-only" in one_line(r, 4)
    assert rows(run) == before


def _damage(db: Path, how: str) -> None:
    data = bytearray(db.read_bytes())
    if how == "truncated":
        db.write_bytes(bytes(data[: len(data) // 2]))
    elif how == "random":
        db.write_bytes(os.urandom(len(data)))
    else:  # pages overwritten in place: the header stays valid
        page = 4096
        for start in range(2 * page, len(data) - page, 3 * page):
            data[start + 100: start + page] = os.urandom(page - 100)
        db.write_bytes(bytes(data))


@pytest.mark.parametrize("how", ["truncated", "random", "overwritten"])
def test_a_damaged_journal_is_refused_by_resume_and_export(tmp_path, how):
    run = tmp_path / "run"
    assert flexflip("sweep", "--out", run, *SMALL).returncode == 0
    conn = sqlite3.connect(run / "trials.sqlite")
    conn.execute("PRAGMA wal_checkpoint(TRUNCATE)")
    conn.close()
    _damage(run / "trials.sqlite", how)
    damaged = (run / "trials.sqlite").read_bytes()
    assert "damaged" in one_line(flexflip("sweep", "--resume", run, "--no-progress"), 2)
    assert "damaged" in one_line(flexflip("export", run, "--csv", tmp_path / "t.csv"), 2)
    assert not (tmp_path / "t.csv").exists()
    assert (run / "trials.sqlite").read_bytes() == damaged  # refused before any write


def _edited(run: Path, edit) -> None:
    m = json.loads((run / "manifest.json").read_text())
    (run / "manifest.json").write_text(json.dumps(edit(m)) if callable(edit) else edit)


def _without(key):
    def edit(m):
        del m[key]
        return m
    return edit


def _set(key, value):
    def edit(m):
        m[key] = value
        return m
    return edit


@pytest.fixture
def stopped_run(tmp_path):
    run = tmp_path / "run"
    r = flexflip("sweep", "--out", run, *SMALL)
    assert r.returncode == 0
    conn = sqlite3.connect(run / "trials.sqlite")
    conn.execute("DELETE FROM trials WHERE trial_index >= 100")  # as if it had stopped there
    conn.commit()
    conn.close()
    return run


@pytest.mark.parametrize(("edit", "said"), [
    (_without("profile"), "'profile'"),
    (_set("profile", []), "'profile'"),
    (_set("grid", {"x": "wide"}), "grid"),
    (_set("seed", "5"), "'seed'"),
    (_set("seed", -3), "'seed'"),
    (_set("order", "sideways"), "'order'"),
    (_without("n_trials"), "'n_trials'"),
    ("[1, 2, 3]", "JSON list"),
    (b"\xff\xfe{}".decode("latin-1"), "not UTF-8"),
    ("{", "unreadable"),
])
def test_a_broken_manifest_is_one_line_and_exit_2(stopped_run, edit, said):
    if isinstance(edit, str) and edit.startswith("ÿ"):
        (stopped_run / "manifest.json").write_bytes(b"\xff\xfe{}")
    else:
        _edited(stopped_run, edit)
    before = rows(stopped_run)
    assert said in one_line(flexflip("sweep", "--resume", stopped_run, "--no-progress"), 2)
    assert rows(stopped_run) == before


@pytest.mark.parametrize(("edit", "said"), [
    (_set("seed", 1), "seed 0 → 1"),
    (_set("order", "serpentine"), 'order "random" → "serpentine"'),
    (_set("n_trials", N_SMALL + 1), f"n_trials {N_SMALL} → {N_SMALL + 1}"),
    (lambda m: {**m, "grid": {**m["grid"], "repeats": 2}}, "grid"),
    (_set("plan_sha256", "0" * 64), "plan_sha256 edited"),
])
def test_a_manifest_edited_away_from_its_plan_is_not_resumed(stopped_run, edit, said):
    _edited(stopped_run, edit)
    before = rows(stopped_run)
    line = one_line(flexflip("sweep", "--resume", stopped_run, "--no-progress"), 2)
    assert "no longer matches the plan" in line and said in line
    assert rows(stopped_run) == before


def test_an_edited_plan_table_is_not_resumed(stopped_run):
    conn = sqlite3.connect(stopped_run / "trials.sqlite")
    conn.execute("UPDATE plan SET theta_deg = 11 WHERE trial_index = 200")
    conn.commit()
    conn.close()
    assert "plan table changed" in one_line(flexflip("sweep", "--resume", stopped_run, "--no-progress"), 2)


def test_a_run_from_before_the_plan_hash_still_resumes(stopped_run):
    _edited(stopped_run, _without("plan_sha256"))
    conn = sqlite3.connect(stopped_run / "trials.sqlite")
    conn.execute("DELETE FROM state WHERE key IN ('plan_sha256', 'plan_fields')")
    conn.commit()
    conn.close()
    r = flexflip("sweep", "--resume", stopped_run, "--no-progress")
    assert r.returncode == 0, r.stderr
    assert len(rows(stopped_run)) == N_SMALL


INJECT_SAVEFIG_FULL = """
import errno
from matplotlib.figure import Figure
_real = Figure.savefig
_n = [0]
def savefig(self, path, *a, **k):
    _n[0] += 1
    if _n[0] == 4:
        with open(path, "wb") as f:
            f.write(b"half a figure")
        raise OSError(errno.ENOSPC, "No space left on device")
    return _real(self, path, *a, **k)
Figure.savefig = savefig
"""


def test_fit_plot_on_a_full_disk_leaves_no_figure(tmp_path):
    run = tmp_path / "run"
    assert flexflip("sweep", "--out", run, *SMALL).returncode == 0
    figs = tmp_path / "figs"
    figs.mkdir()
    r = cli("fit", run, "--plot", figs, "--n-boot", "50", inject=INJECT_SAVEFIG_FULL)
    assert "the disk is full" in one_line(r, 4)
    assert list(figs.iterdir()) == []


def test_theory_map_on_a_full_disk_leaves_no_partial_file(tmp_path):
    r = cli("theory", "map", "--nx", "41", "--nz", "21", "--out", tmp_path / "map.csv", "--plot", tmp_path / "map.png",
            fsize=16 * 1024)
    assert "cannot write" in one_line(r, 4)
    assert list(tmp_path.iterdir()) == []


def _can_mount_tmpfs() -> bool:
    try:
        return subprocess.run(["unshare", "-rm", "sh", "-c", "mount -t tmpfs -o size=4k tmpfs /mnt"],
                              capture_output=True).returncode == 0
    except OSError:
        return False


def on_small_tmpfs(size: str, mount: Path, *args: object) -> tuple[subprocess.CompletedProcess, list[str]]:
    """The real entry point with `mount` a tmpfs of `size` (a mount namespace of its own, no root
    needed): what it printed, and what it left on the tmpfs (which goes with the namespace)."""
    mount.mkdir(exist_ok=True)
    listing = mount.parent / f"{mount.name}.listing"
    script = 'mount -t tmpfs -o size="$0" tmpfs "$1" || exit 99; m=$1; l=$2; shift 2; "$@"; rc=$?; ' \
             '(cd "$m" && find . | sort) > "$l"; exit $rc'
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    r = subprocess.run(["unshare", "-rm", "sh", "-c", script, size, str(mount), str(listing),
                        sys.executable, "-m", "flexflip_cli", *map(str, args)], capture_output=True, text=True, env=env)
    assert r.returncode != 99, r.stderr
    return r, listing.read_text().split()


@pytest.fixture(scope="module")
def small_run(tmp_path_factory):
    run = tmp_path_factory.mktemp("full") / "run"
    assert flexflip("sweep", "--out", run, *SMALL).returncode == 0
    return run


WRITERS = {
    "package": ["export", "{run}", "--package", "{out}/pkg"],
    "report": ["report", "{run}", "--out", "{out}/rep", "--n-boot", "10"],
    "csv": ["export", "{run}", "--csv", "{out}/t.csv"],
    "parquet": ["export", "{run}", "--parquet", "{out}/t.parquet"],
    "figures": ["fit", "{run}", "--plot", "{out}/figs", "--n-boot", "10"],
}


@pytest.mark.skipif(not _can_mount_tmpfs(), reason="no mount namespace for a small tmpfs here")
@pytest.mark.parametrize("what", WRITERS)
def test_every_writer_on_a_full_tmpfs_exits_4_and_leaves_nothing(small_run, tmp_path, what):
    failed = 0
    for size in ("8k", "40k", "120k", "400k"):
        args = [a.format(run=small_run, out=tmp_path / "small") for a in WRITERS[what]]
        r, left = on_small_tmpfs(size, tmp_path / "small", *args)
        if r.returncode == 0:
            assert len(left) > 1 and not any(".partial" in p for p in left), (size, left)
            if what == "package":  # whole: the figures too, the run supports a fit
                assert "./pkg/figures/fig5_feasible_3d.png" in left, (size, left)
            continue
        failed += 1
        assert "the disk is full" in one_line(r, 4), (size, r.stderr)
        assert left == ["."], (size, left)  # no half-written file, no empty folder
    assert failed >= 1  # the smallest tmpfs is too small for any of them


def test_a_report_cut_short_by_the_file_size_limit_leaves_nothing(small_run, tmp_path):
    # The page is the largest file (its figures are embedded): the limit cuts it, not a figure.
    r = cli("report", small_run, "--out", tmp_path / "rep", "--n-boot", "10", fsize=200 * 1024)
    assert "cannot write" in one_line(r, 4)
    assert list(tmp_path.iterdir()) == []
