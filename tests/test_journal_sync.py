"""How hard each commit is pushed to the disk: fsync on a real rig, WAL-durable on mocks and dry runs."""

from __future__ import annotations

import re

from flexflip_cli import sweeps
from flexflip_cli.grid import AxisRange, GridSpec
from flexflip_cli.profile import load_profile
from helpers import PAPER_PROFILE

GRID = GridSpec(AxisRange(60, 60, 1), AxisRange(126, 127, 1), AxisRange(6, 6, 1), 1)
PRAGMA = {0: "off", 1: "normal", 2: "full", 3: "extra"}


def synchronous_of(store) -> str:
    try:
        return PRAGMA[store.conn.execute("PRAGMA synchronous").fetchone()[0]]
    finally:
        store.close()


def test_a_real_rig_fsyncs_every_commit_a_mock_or_dry_run_does_not(tmp_path):
    real = load_profile(PAPER_PROFILE)
    assert not real.is_mock and sweeps.journal_sync(real) == "full"
    assert sweeps.journal_sync(real.as_dry_run()) == "normal"
    assert sweeps.journal_sync(load_profile()) == "normal"
    # The setting reaches the journal's connection, on creation and on --resume.
    store = sweeps.create_run(tmp_path / "dry", real.as_dry_run(), GRID, "random", 0)
    assert synchronous_of(store) == "normal"
    store, prof = sweeps.open_run(tmp_path / "dry")
    assert prof.dry_run and synchronous_of(store) == "normal"


def test_the_profile_can_ask_for_fsync_on_a_dry_run_too(tmp_path):
    text = PAPER_PROFILE.read_text()
    text, n = re.subn(r'^journal_sync = "auto"$', 'journal_sync = "full"', text, flags=re.M)
    assert n == 1
    path = tmp_path / "p.toml"
    path.write_text(text)
    prof = load_profile(path).as_dry_run()
    assert sweeps.journal_sync(prof) == "full"
    assert synchronous_of(sweeps.create_run(tmp_path / "run", prof, GRID, "random", 0)) == "full"
