"""Several sweeps creating the same run at the same instant, and creators killed half-way."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from flexflip_cli import sweeps
from flexflip_cli.errors import StoreError
from flexflip_cli.profile import load_profile
from flexflip_cli.store import RunStore, read_trials
from helpers import ROOT, small_grid

pytestmark = pytest.mark.slow

SMALL = ["--x", "40:80:20", "--z", "120:132:4", "--theta", "0:12:4", "--repeats", "1", "--no-progress"]


def test_threads_creating_one_run_at_once_give_one_run_and_clean_refusals(tmp_path):
    prof = load_profile()
    out = tmp_path / "new"
    n = 8
    barrier = threading.Barrier(n)
    results: list[object] = [None] * n
    real_rename = os.rename

    def rename_together(src, dst):
        if str(dst) == str(out):
            barrier.wait(10)  # every creator has its partial directory ready: all rename at once
        return real_rename(src, dst)

    def create(i):
        try:
            store = sweeps.create_run(out, prof, small_grid(1), "random", i)
            store.close()
            results[i] = store
        except StoreError as exc:
            results[i] = exc

    os.rename = rename_together
    try:
        threads = [threading.Thread(target=create, args=(i,)) for i in range(n)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(30)
    finally:
        os.rename = real_rename
    stores = [r for r in results if isinstance(r, RunStore)]
    refusals = [r for r in results if isinstance(r, StoreError)]
    assert len(stores) == 1 and len(refusals) == n - 1
    assert all("already holds a run" in str(e) for e in refusals)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["new"]  # no partial left behind
    store, prof = sweeps.open_run(out)
    assert sweeps.run_stored(store, prof).status == "finished"
    assert len(read_trials(out)) == small_grid(1).n_trials


def test_concurrent_sweep_processes_one_wins_the_others_say_one_line(tmp_path):
    out = tmp_path / "new"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    procs = [subprocess.Popen([sys.executable, "-m", "flexflip_cli", "sweep", "--out", str(out), "--seed", str(i), *SMALL],
                              env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for i in range(12)]
    results = [(p.wait(120), *p.communicate()) for p in procs]
    codes = sorted(code for code, _, _ in results)
    assert codes == [0] + [2] * 11, [err for _, _, err in results]
    for code, _, err in results:
        if code == 2:
            lines = err.strip().splitlines()
            assert len(lines) == 1 and lines[0].startswith("flexflip: error: ") and "Traceback" not in err, err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["new"]


CREATOR = """
import os, signal, sys
from pathlib import Path
from flexflip_cli import sweeps
from flexflip_cli.profile import load_profile
from helpers import small_grid
real_rename = os.rename
def rename(src, dst):
    if str(dst) == sys.argv[1]:
        print("partial ready", flush=True)
        if sys.argv[2] == "die":
            os.kill(os.getpid(), signal.SIGKILL)  # kill -9 half-way through creating the run
        sys.stdin.readline()  # a creator that is still at work
    return real_rename(src, dst)
os.rename = rename
sweeps.create_run(Path(sys.argv[1]), load_profile(), small_grid(1), "random", 0)
"""


def _creator(out: Path, how: str) -> subprocess.Popen:
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), str(ROOT / "tests")])}
    proc = subprocess.Popen([sys.executable, "-c", CREATOR, str(out), how], env=env, stdin=subprocess.PIPE,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "partial ready"
    return proc


def test_partials_of_killed_creators_are_removed_and_live_ones_kept(tmp_path):
    out = tmp_path / "run"
    killed = _creator(out, "die")
    killed.communicate(timeout=30)
    assert killed.returncode == -signal.SIGKILL
    dead = [p.name for p in tmp_path.iterdir()]
    assert len(dead) == 1 and dead[0].startswith(".run.") and dead[0].endswith(".partial")
    live = _creator(out, "wait")  # its creation removes the killed creator's partial
    mine = [p.name for p in tmp_path.iterdir()]
    assert len(mine) == 1 and mine != dead
    long_ago = time.time() - 3600
    old = tmp_path / ".run.old0.partial"  # an older flexflip's leftover (no lock file), long abandoned
    old.mkdir()
    os.utime(old, (long_ago, long_ago))
    (tmp_path / ".run.new0.partial").mkdir()  # no lock file yet, but just made: maybe a creator's
    other = tmp_path / ".other.x.partial"  # another name's: not this creation's to judge
    other.mkdir()
    os.utime(other, (long_ago, long_ago))
    try:
        r = subprocess.run([sys.executable, "-m", "flexflip_cli", "sweep", "--out", str(out), *SMALL],
                           env={**os.environ, "PYTHONPATH": str(ROOT)}, capture_output=True, text=True)
        assert r.returncode == 0, r.stderr
        # The old leftover is gone; the live creator's, the fresh one and another name's are kept.
        assert sorted(p.name for p in tmp_path.iterdir()) == sorted([*mine, ".other.x.partial", ".run.new0.partial", "run"])
        _, err = live.communicate("\n", timeout=30)  # the live creator goes on: the run is taken
        assert live.returncode != 0 and "already holds a run" in err
    finally:
        if live.poll() is None:
            live.kill()
            live.communicate()
    assert sorted(p.name for p in tmp_path.iterdir()) == [".other.x.partial", ".run.new0.partial", "run"]


KILLED_BEFORE_THE_LOCK = """
import os, signal, sys
from pathlib import Path
from flexflip_cli import sweeps
from flexflip_cli.profile import load_profile
from helpers import small_grid
real_open = os.open
def open_(path, flags, *a, **k):
    if str(path).endswith(".lock.new"):  # the partial directory exists; its lock does not yet
        print("partial made", flush=True)
        if sys.argv[2] == "die":
            os.kill(os.getpid(), signal.SIGKILL)
        sys.stdin.readline()
    return real_open(path, flags, *a, **k)
os.open = open_
sweeps.create_run(Path(sys.argv[1]), load_profile(), small_grid(1), "random", 0)
"""


def test_a_creator_killed_before_its_lock_is_known_by_the_partials_name(tmp_path):
    out = tmp_path / "run"
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), str(ROOT / "tests")])}

    def creator(how):
        proc = subprocess.Popen([sys.executable, "-c", KILLED_BEFORE_THE_LOCK, str(out), how], env=env,
                                stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        assert proc.stdout.readline().strip() == "partial made", proc.communicate()
        return proc

    killed = creator("die")
    killed.communicate(timeout=30)
    assert killed.returncode == -signal.SIGKILL
    (dead,) = [p.name for p in tmp_path.iterdir()]
    assert not (tmp_path / dead / ".lock").exists()  # just made, no lock in it: only its name tells
    live = creator("wait")  # its creation removes the killed one's at once (no minute's wait)
    try:
        (mine,) = [p.name for p in tmp_path.iterdir()]
        assert mine != dead
        r = subprocess.run([sys.executable, "-m", "flexflip_cli", "sweep", "--out", str(out), *SMALL],
                           env={**os.environ, "PYTHONPATH": str(ROOT)}, capture_output=True, text=True)
        assert r.returncode == 0, r.stderr
        assert sorted(p.name for p in tmp_path.iterdir()) == sorted([mine, "run"])  # the live one's is kept
    finally:
        live.kill()
        live.communicate()
