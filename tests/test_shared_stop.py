"""`flexflip stop --store URL --run R`: every worker of a shared run finishes its trial and stops
(resumable); a worker started afterwards works on; a run nobody works is refused in one line.
Real `flexflip worker` processes on mock profiles against the session's PostgreSQL server."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import time
import uuid
from pathlib import Path

import pytest

psycopg = pytest.importorskip("psycopg")

from flexflip_cli import sweeps  # noqa: E402
from flexflip_cli.grid import AxisRange, GridSpec  # noqa: E402
from flexflip_cli.profile import load_profile  # noqa: E402
from flexflip_cli.shared_store import SharedRun, create_shared_run  # noqa: E402
from tests.helpers import MOCK_PROFILE, ROOT, flexflip  # noqa: E402

pytestmark = pytest.mark.slow

GRID = GridSpec(AxisRange(40, 80, 10), AxisRange(120, 130, 2), AxisRange(0, 12, 4), 2)  # 240 trials


def rig_profile(tmp_path: Path, name: str, lease_s: float = 1.5) -> Path:
    text = re.sub(r'^name = "mock"', f'name = "{name}"', MOCK_PROFILE.read_text(), flags=re.M)
    text = re.sub(r"^(max_consecutive_faults = \d+)", rf"\1\nlease_s = {lease_s}", text, flags=re.M)
    path = tmp_path / f"{name}.toml"
    path.write_text(text)
    return path


def query(url: str, sql: str, *params):
    with psycopg.connect(url, autocommit=True) as conn:
        cur = conn.execute(sql, params)
        return cur.fetchall() if cur.description else []


def start_worker(url: str, run: str, profile: Path, factor: float) -> subprocess.Popen:
    env = {**os.environ, "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    return subprocess.Popen([sys.executable, "-m", "flexflip_cli", "worker", "--store", url, "--run", run,
                             "--profile", str(profile), "--no-progress", "--real-time-factor", str(factor)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)


def wait_for(predicate, timeout_s: float = 120.0, what: str = "condition") -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.05)


def test_stop_on_a_shared_store_stops_every_worker_after_its_trial_and_the_run_goes_on_later(pg_server, tmp_path):
    url = pg_server.url
    ref = SharedRun(url, f"test-{uuid.uuid4().hex[:10]}")
    trials, manifest = sweeps.plan_run(load_profile(), GRID, "random", 0)
    create_shared_run(ref, manifest, trials)
    workers = [start_worker(url, ref.name, rig_profile(tmp_path, f"rig{c}"), 0.01) for c in "AB"]
    try:
        wait_for(lambda: query(url, "SELECT COUNT(DISTINCT worker) FROM flexflip_trials WHERE run = %s", ref.name)[0][0] == 2,
                 what="both workers to commit a trial")
        r = flexflip("stop", "--store", url, "--run", ref.name, "--json", timeout=120)
        assert r.returncode == 0, r.stderr
        doc = json.loads(r.stdout)
        assert len(doc["asked"]) == 2 and doc["state"] == "stopped", doc
        assert "asked 2 workers" in r.stderr
        outs = [w.communicate(timeout=60) for w in workers]
    finally:
        for w in workers:
            if w.poll() is None:
                w.kill()
    for w, (out, err) in zip(workers, outs):
        assert w.returncode == 130, err  # stopped, resumable
        assert "asked to stop (flexflip stop)" in err
    done, planned = (query(url, f"SELECT COUNT(*) FROM flexflip_{t} WHERE run = %s", ref.name)[0][0] for t in ("trials", "plan"))
    assert 0 < done < planned
    # Each finished its trial: nothing left claimed, no trial aborted, every row committed once.
    assert query(url, "SELECT COUNT(*) FROM flexflip_plan WHERE run = %s AND state = 'claimed'", ref.name)[0][0] == 0
    assert query(url, "SELECT COUNT(*) FROM flexflip_attempts WHERE run = %s AND outcome = 'aborted'", ref.name)[0][0] == 0
    assert query(url, "SELECT COUNT(*) FROM flexflip_plan WHERE run = %s AND state = 'done'", ref.name)[0][0] == done
    assert sorted(r[0] for r in query(url, "SELECT status FROM flexflip_workers WHERE run = %s", ref.name)) == ["stopped"] * 2

    # Nobody works it now: a stop is refused in one line.
    r = flexflip("stop", "--store", url, "--run", ref.name)
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "nothing to stop" in r.stderr, r.stderr
    # A worker started after the stop works on to the end.
    again = start_worker(url, ref.name, rig_profile(tmp_path, "rigC"), 0.0)
    out, err = again.communicate(timeout=120)
    assert again.returncode == 0, err
    assert query(url, "SELECT COUNT(*) FROM flexflip_trials WHERE run = %s", ref.name)[0][0] == planned


@pytest.mark.parametrize("args", [["--run", "no-such-run"], [], ["somedir"]])
def test_bad_stop_input_on_a_store_is_one_line_exit_2(pg_server, args, tmp_path):
    extra = ["--store", pg_server.url] if args != ["somedir"] else ["--store", pg_server.url, "--run", "x"]
    r = flexflip("stop", *args, *extra, cwd=tmp_path)
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and r.stderr.startswith("flexflip: error: "), r.stderr
    assert list(tmp_path.iterdir()) == []
