"""Every command of the README's tour, as written, in a fresh directory; and the example data."""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from helpers import ROOT


def tour_lines() -> list[str]:
    """The command lines of the README's `## A tour` block, comments dropped."""
    text = (ROOT / "README.md").read_text()
    section = text[text.index("## A tour"):]
    block = re.search(r"```sh\n(.*?)```", section, re.S).group(1)
    lines = [line.split("  #")[0].strip() for line in block.splitlines()]
    return [line for line in lines if line]


def test_the_tour_block_is_found_and_runs_flexflip_only():
    lines = tour_lines()
    assert len(lines) > 20 and all(line.startswith("flexflip") for line in lines)


# What the tour writes, checked after the lines that name it have run.
TOUR_OUTPUTS = ("runs/a/manifest.json", "a.csv", "a.parquet", "figs", "report.html", "tag0.png",
                "map.csv", "fig3.png", "fig4.png", "fig6.png", "runs/m/trials.sqlite")


def _mentions(line: str, token: str) -> bool:
    return re.search(rf"(?<![\w/.-]){re.escape(token)}(?![\w-])", line) is not None


def _output_token(path: str) -> str:
    """The word of a tour line that names where `path` is written: runs/NAME or the top entry."""
    parts = path.split("/")
    return "/".join(parts[:2]) if parts[0] == "runs" else parts[0]


def tour_groups() -> list[list[str]]:
    """The tour's lines in groups that share no run directory, each in README order: a line that
    reads runs/NAME runs after the line that wrote it, in the same fresh directory."""
    lines = tour_lines()
    group_of = list(range(len(lines)))

    def root(i: int) -> int:
        while group_of[i] != i:
            i = group_of[i]
        return i

    first_with: dict[str, int] = {}
    for i, line in enumerate(lines):
        for run in re.findall(r"runs/[\w-]+", line):
            if run in first_with:
                group_of[root(i)] = root(first_with[run])
            else:
                first_with[run] = i
    groups: dict[int, list[str]] = {}
    for i, line in enumerate(lines):
        groups.setdefault(root(i), []).append(line)
    return list(groups.values())


def test_the_tour_groups_keep_every_line_once_in_order_and_name_every_output():
    groups = tour_groups()
    assert sorted(line for g in groups for line in g) == sorted(tour_lines())
    order = {line: i for i, line in enumerate(tour_lines())}
    assert all([order[line] for line in g] == sorted(order[line] for line in g) for g in groups)
    runs_a = next(g for g in groups if any(_mentions(line, "runs/a") for line in g))
    assert any(line.startswith("flexflip sweep --resume runs/a") for line in runs_a)
    for path in TOUR_OUTPUTS:
        assert sum(any(_mentions(line, _output_token(path)) for line in g) for g in groups) == 1, path


@pytest.mark.slow
@pytest.mark.parametrize("lines", tour_groups(), ids=lambda g: re.sub(r"\W+", "-", g[0][len("flexflip "):])[:48])
def test_every_tour_command_runs_as_written(tmp_path, lines):
    # A fresh directory with what a checkout gives a newcomer: the profiles and the example data.
    for folder in ("data", "hardware_profiles"):
        shutil.copytree(ROOT / folder, tmp_path / folder)  # symlinks copied as files
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    (bin_dir / "flexflip").write_text(f'#!/bin/sh\nexec "{sys.executable}" -m flexflip_cli "$@"\n')
    (bin_dir / "flexflip").chmod(0o755)
    env = {**os.environ, "PYTHONPATH": str(ROOT), "PATH": f"{bin_dir}{os.pathsep}{os.environ['PATH']}"}
    for line in lines:
        r = subprocess.run(["bash", "-c", line], cwd=tmp_path, env=env, capture_output=True, text=True,
                           stdin=subprocess.DEVNULL)
        assert r.returncode == 0, f"{line}\n{r.stderr[-2000:]}"
    for written in TOUR_OUTPUTS:
        if any(_mentions(line, _output_token(written)) for line in lines):
            assert (tmp_path / written).exists(), written


def test_locate_recovers_the_pose_the_example_frame_was_rendered_at(tmp_path):
    from helpers import invoke

    r = invoke("locate", "--image", ROOT / "data" / "frame.png", "--profile",
               ROOT / "hardware_profiles" / "paper_ur10.toml", "--json")
    assert r.exit_code == 0, r.output
    got, truth = json.loads(r.stdout), json.loads((ROOT / "data" / "frame_pose.json").read_text())
    assert np.linalg.norm(np.multiply(got["t_cam_tag_m"], 1000.0) - truth["t_cam_tag_mm"]) < 2.0
    cos = (np.trace(np.asarray(got["R_cam_tag"]).T @ np.asarray(truth["R_cam_tag"])) - 1) / 2
    assert np.degrees(np.arccos(np.clip(cos, -1, 1))) < 1.0


@pytest.mark.parametrize("source", ["csv", "images"])
def test_the_example_finger_gives_its_curvature_per_mpa(tmp_path, source):
    from helpers import invoke

    data = ROOT / "data"
    args = (["--csv", data / "curvature.csv"] if source == "csv" else
            ["--images", data / "finger_images", "--pressures", "0.05,0.1,0.15,0.2,0.25,0.3", "--mm-per-px", "0.25"])
    r = invoke("calibrate-finger", *args, "--out", tmp_path / "k.json")
    assert r.exit_code == 0, r.output
    assert json.loads((tmp_path / "k.json").read_text())["k_per_mpa"] == pytest.approx(0.12, rel=0.03)


def test_the_example_data_holds_the_papers_numbers():
    import pandas as pd

    from flexflip_cli.grid import GridSpec

    table = pd.read_csv(ROOT / "data" / "table2_paper.csv")
    assert list(table.trials) == [65] * 6 and list(table.successes) == [51, 56, 58, 62, 59, 61]
    assert GridSpec.from_toml(ROOT / "data" / "paper_grid.toml") == GridSpec.paper()
    run = pd.read_csv(ROOT / "data" / "example_run.csv")
    assert {"trial_index", "x_mm", "z_mm", "theta_deg", "outcome", "success"} <= set(run.columns)
    assert len(run) == 3 * 20 * 13 * 3


def test_ci_runs_readme_command_b_verbatim():
    """`.ci/run` runs README's set-up command (b) as written, so CI checks what a newcomer runs;
    after it only the tests it leaves out (`slow`) and the documentation site's strict build."""
    text = (ROOT / "README.md").read_text()
    section = text[text.index("(b) Install what the tests need"):]
    command = re.search(r"```sh\n(.*?)\n```", section, re.S).group(1).strip()
    ci_lines = [line.strip() for line in (ROOT / ".ci" / "run").read_text().splitlines()
                if line.strip() and not line.startswith("#")]
    at = ci_lines.index(command)
    assert '-m "not slow"' in command
    assert ci_lines[at + 1:] == ["python -m pytest -q -n 3 -m slow",
                                 "pip install '.[docs]' && mkdocs build --strict --site-dir \"$(mktemp -d)\""]
    if " -n " in f"{command} ":  # workers need pytest-xdist in the test extra the command installs
        import tomllib

        test_extra = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["optional-dependencies"]["test"]
        assert any(req.startswith("pytest-xdist") for req in test_extra)
