"""Unattended logging: progress lines without a terminal, the event log, a bar that fits."""

import io
import json
import re
import signal
import subprocess
import sys
import time

import pytest
from helpers import MOCK_PROFILE, flexflip
from hypothesis import given
from hypothesis import strategies as st

from flexflip_cli.events import EVENTS_FILE, Event, EventLog, read_events
from flexflip_cli.progress import ProgressLines, fit_line, progress_fields, terminal_bar
from flexflip_cli.runner import SweepProgress

ARGS = ["--x", "40:80:20", "--z", "120:132:4", "--theta", "0:12:4", "--repeats", "3"]
LINE = re.compile(r"^flexflip: progress (\d+)/(\d+) \((\d+\.\d) %\), success (\S+.*?), faults (\d+), ETA (.+) \(rig time (.+)\)$")


def feed(lines: ProgressLines, clock: list, total: int, trial_s: float) -> None:
    lines(SweepProgress(0, total, 0, 0, 0, 0.0, 0.0))
    for done in range(1, total + 1):
        clock[0] += trial_s
        lines(SweepProgress(done, total, done // 2, done - done // 2, 0, done * 14.0, 14.0))


def printed(buf: io.StringIO) -> list[tuple[int, ...]]:
    out = []
    for line in buf.getvalue().splitlines():
        m = LINE.match(line)
        assert m, line
        out.append(int(m.group(1)))
    return out


def test_a_line_every_percent_when_trials_are_fast():
    clock, buf = [0.0], io.StringIO()
    feed(ProgressLines(buf, clock=lambda: clock[0]), clock, 1000, 0.5)  # 10 trials = 5 s < 60 s
    assert printed(buf) == list(range(0, 1001, 10))


def test_a_line_every_minute_when_trials_are_slow():
    clock, buf = [0.0], io.StringIO()
    feed(ProgressLines(buf, clock=lambda: clock[0]), clock, 100_000, 7.0)  # 1 % = 7000 s
    done = printed(buf)
    # The first trial at or after 60 s since the last line: 60 / 7 → every 9th trial (63 s).
    assert done[:4] == [0, 9, 18, 27] and done[-1] == 100_000
    assert all(b - a == 9 for a, b in zip(done[1:-2], done[2:-1]))


def test_the_line_says_done_success_faults_and_eta():
    clock, buf = [0.0], io.StringIO()
    lines = ProgressLines(buf, clock=lambda: clock[0])
    lines(SweepProgress(0, 200, 0, 0, 0, 0.0, 0.0))
    clock[0] = 100.0
    lines(SweepProgress(50, 200, 30, 10, 3, 700.0, 14.0))
    last = buf.getvalue().splitlines()[-1]
    # 100 s for 50 trials here → 150 left take 300 s; rig: 14 s × 150 = 2100 s.
    assert last == "flexflip: progress 50/200 (25.0 %), success 30/40 (75.0 %), faults 3, ETA 0:05:00 (rig time 0:35:00)"


@given(st.integers(1, 240), st.integers(0, 10**7), st.integers(1, 10**7), st.integers(0, 10**6), st.floats(0, 1e6))
def test_the_bar_line_always_fits(width, done, total, faults, eta):
    p = SweepProgress(min(done, total), total, min(done, total) // 3, min(done, total) // 3, faults, 1e5, 13.9)
    line = fit_line(progress_fields(p, eta, 120.0), width, p.done / total)
    assert len(line) <= width
    if width >= 40:
        assert "━" in line or "─" in line                      # a bar from 40 columns up
        assert f"{p.done}/{p.total}" in line
    elif width >= len(f"{p.done}/{p.total}"):
        assert "━" not in line and "─" not in line and line.startswith(f"{p.done}/{p.total}")


def render_bar(width: int) -> list[str]:
    from rich.console import Console

    buf = io.StringIO()
    console = Console(file=buf, width=width, force_terminal=True, color_system=None, legacy_windows=False)
    with terminal_bar(console) as update:
        update(SweepProgress(0, 9100, 0, 0, 0, 0.0, 0.0))
        update(SweepProgress(130, 9100, 80, 50, 2, 1820.0, 14.0))
    text = re.sub(r"\x1b\[[0-9;?]*[A-Za-z]", "", buf.getvalue())
    return [ln for ln in re.split(r"[\r\n]", text) if ln.strip()]


def test_the_bar_fits_80_columns_and_degrades_below_40():
    wide = render_bar(80)[-1]
    assert len(wide) <= 80 and "130/9100" in wide and "success 80/130 (62%)" in wide and "ETA" in wide
    assert "faults 2" in wide and wide.startswith("─")   # 1.4 % of a 12-cell bar: none filled yet
    narrow = render_bar(30)[-1]
    assert len(narrow) <= 30 and narrow.startswith("130/9100") and "━" not in narrow and "─" not in narrow


def test_sweep_without_a_terminal_logs_progress_lines(tmp_path):
    r = flexflip("sweep", "--out", tmp_path / "run", *ARGS)
    assert r.returncode == 0, r.stderr
    lines = [ln for ln in r.stderr.splitlines() if ln.startswith("flexflip: progress")]
    assert all(LINE.match(ln) for ln in lines)
    # 3 x × 4 z × 4 θ × 3 repeats = 144 trials
    assert lines[0].startswith("flexflip: progress 0/144") and lines[-1].startswith("flexflip: progress 144/144 (100.0 %)")
    assert 100 <= len(lines) <= 146           # every 1 % of 144 trials is each trial; never twice the end


@pytest.mark.slow
def test_the_event_log_of_a_faulty_sweep_then_a_stop_and_a_resume(tmp_path):
    profile = tmp_path / "faulty.toml"
    profile.write_text(MOCK_PROFILE.read_text().replace("tag_lost = 0.0", "tag_lost = 0.05"))
    run = tmp_path / "run"
    r = flexflip("sweep", "--profile", profile, "--out", run, "--no-progress", *ARGS)
    assert r.returncode == 0, r.stderr
    events = read_events(run)
    kinds = [e["event"] for e in events]
    assert kinds[0] == "start" and kinds[-1] == "finish" and "fault" in kinds and "retry" in kinds
    for e in events:
        assert set(e) >= {"event", "time", "reason", "done", "total"}
    faults = [e for e in events if e["event"] == "fault"]
    assert all("tag" in e["reason"].lower() and isinstance(e["trial_index"], int) for e in faults)
    # One JSON object per line, whole.
    raw = (run / EVENTS_FILE).read_text().splitlines()
    assert [json.loads(line)["event"] for line in raw] == kinds
    assert events[-1]["done"] == events[-1]["total"] == 144


@pytest.mark.slow
def test_stop_and_resume_are_logged(tmp_path):
    run = tmp_path / "run"
    big = ["--x", "30:90:10", "--z", "116:135:1", "--theta", "0:12:4", "--repeats", "2", "--no-progress"]
    proc = subprocess.Popen([sys.executable, "-m", "flexflip_cli", "sweep", "--out", str(run), *big],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    while True:
        line = proc.stderr.readline()
        assert line, "the sweep ended before it started"
        if line.startswith("run "):
            break
    while not any(e["event"] == "start" for e in read_events(run)):
        time.sleep(0.01)
    proc.send_signal(signal.SIGINT)
    proc.communicate(timeout=120)
    assert proc.returncode == 130
    r = flexflip("sweep", "--resume", run, "--no-progress")
    assert r.returncode == 0, r.stderr
    kinds = [e["event"] for e in read_events(run)]
    assert kinds[0] == "start" and "stop" in kinds and kinds[kinds.index("stop") + 1] == "resume" and kinds[-1] == "finish"
    stop = read_events(run)[kinds.index("stop")]
    assert "resume" in stop["reason"] and 0 < stop["done"] < stop["total"]


def test_a_torn_last_line_is_ended_before_the_next_event(tmp_path):
    run = tmp_path / "run"
    r = flexflip("sweep", "--out", run, "--no-progress", "--x", "60", "--z", "127", "--theta", "6", "--repeats", "2")
    assert r.returncode == 0, r.stderr
    path = run / EVENTS_FILE
    whole = path.read_bytes()
    finish = whole.splitlines()[-1]
    path.write_bytes(whole + finish[: len(finish) // 2])  # a kill in the middle of a write
    EventLog(run)(Event("stop", "2026-12-25T10:00:00Z", "a later event", {"done": 2, "total": 2}))
    lines = path.read_bytes().splitlines()
    assert lines[-2] == finish[: len(finish) // 2] and json.loads(lines[-1])["reason"] == "a later event"
    assert [e["event"] for e in read_events(run)] == ["start", "finish", "stop"]


def test_readers_skip_only_the_torn_part_of_a_line(tmp_path):
    # What a writer without the torn-line check left: an event appended onto a torn one.
    events = [{"event": "start", "time": "t0", "reason": "", "done": 0, "total": 3},
              {"event": "fault", "time": "t1", "reason": 'tag "7" lost {"event": x}', "done": 1, "total": 3},
              {"event": "finish", "time": "t2", "reason": "", "done": 3, "total": 3}]
    lines = [json.dumps(e, ensure_ascii=False) for e in events]
    torn = lines[1][:40] + lines[1]  # the torn attempt, then the whole event
    (tmp_path / EVENTS_FILE).write_text("\n".join([lines[0], torn, lines[2][:25] + lines[2], lines[0][:10]]) + "\n")
    assert read_events(tmp_path) == events  # the last line is torn with nothing after it: skipped
