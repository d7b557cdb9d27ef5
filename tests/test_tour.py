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


@pytest.mark.slow
def test_every_tour_command_runs_as_written(tmp_path):
    # A fresh directory with what a checkout gives a newcomer: the profiles and the example data.
    for folder in ("data", "hardware_profiles"):
        shutil.copytree(ROOT / folder, tmp_path / folder)  # symlinks copied as files
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    (bin_dir / "flexflip").write_text(f'#!/bin/sh\nexec "{sys.executable}" -m flexflip_cli "$@"\n')
    (bin_dir / "flexflip").chmod(0o755)
    env = {**os.environ, "PYTHONPATH": str(ROOT), "PATH": f"{bin_dir}{os.pathsep}{os.environ['PATH']}"}
    for line in tour_lines():
        r = subprocess.run(["bash", "-c", line], cwd=tmp_path, env=env, capture_output=True, text=True,
                           stdin=subprocess.DEVNULL)
        assert r.returncode == 0, f"{line}\n{r.stderr[-2000:]}"
    for written in ("runs/a/manifest.json", "a.csv", "a.parquet", "figs", "report/report.html", "tag0.png",
                    "map.csv", "fig3.png", "fig4.png", "fig6.png", "runs/m/trials.sqlite"):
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
