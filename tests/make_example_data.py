"""Writes the example data of the top-level data/ directory (run from the repository root).

    python tests/make_example_data.py

Everything here is generated from a stated truth, so tests can check the commands recover it:
the camera frame renders tag 0 of paper_ur10.toml at a known pose through that profile's lens;
the finger images draw constant-curvature arcs at a known curvature per MPa; the recorded run is a
mock sweep (seeded). The paper's grid and Table II are the paper's own numbers.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT / "data"
sys.path[:0] = [str(ROOT / "tests"), str(ROOT)]

# The finger's truth: curvature (1/mm) per MPa, and the pressures of the images and the CSV.
K_PER_MPA = 0.12
PRESSURES_MPA = (0.05, 0.10, 0.15, 0.20, 0.25, 0.30)
MM_PER_PX = 0.25
# The camera frame's truth: T_cam_tag (mm, deg) as vision_render.look_at arguments.
FRAME_LOOK_AT = {"distance_mm": 300.0, "tilt_deg": 20.0, "tilt_axis_deg": 30.0, "roll_deg": 10.0,
                 "offset_mm": (40.0, 25.0)}
# Table II of the paper (successes / trials at the recommended configuration).
TABLE_II = (("Writing paper (70 gsm)", 70, 51, 65, 78.5), ("Printing paper (80 gsm)", 80, 56, 65, 86.2),
            ("Laid paper (100 gsm)", 100, 58, 65, 89.2), ("Texture paper (140 gsm)", 140, 62, 65, 95.4),
            ("Kraft paper (160 gsm)", 160, 59, 65, 90.7), ("Color cardboard (200 gsm)", 200, 61, 65, 93.8))
# The planted hand of data/planted_hand.toml: paper_ur10.toml with these [hand] / [mechanics]
# values (the profile has 29, 42.4, 4, 0.6, 1.0, 0.5), for `calibrate-model` to recover.
PLANTED_HAND = {"base_offset_mm": 31.5, "base_depth_mm": 41.0, "compliance_mm": 5.5, "flip_energy_n_mm": 1.2,
                "position_noise_mm": 0.7, "angle_noise_deg": 0.8}


def write_grid() -> None:
    (DATA / "paper_grid.toml").write_text(
        "# The paper's Table I: x 30–90 mm step 10, z 116–135 mm step 1, θ 0–12° step 1, 5 repeats.\n"
        "x = [30, 90, 10]\nz = [116, 135, 1]\ntheta = [0, 12, 1]\nrepeats = 5\n")


def write_table_ii() -> None:
    lines = ["label,gsm,successes,trials,rate_pct_printed"]
    lines += [f'"{label}",{gsm},{k},{n},{pct}' for label, gsm, k, n, pct in TABLE_II]
    (DATA / "table2_paper.csv").write_text("\n".join(lines) + "\n")


def write_recorded_run() -> None:
    """A mock sweep of the paper's grid at x 50–70 mm, 3 repeats, exported as CSV (what `export` writes)."""
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    with tempfile.TemporaryDirectory() as tmp:
        run = Path(tmp) / "run"
        flexflip = [sys.executable, "-m", "flexflip_cli"]
        subprocess.run([*flexflip, "sweep", "--grid", str(DATA / "paper_grid.toml"), "--x", "50:70:10",
                        "--repeats", "3", "--seed", "7", "--out", str(run), "--no-progress"], env=env, check=True)
        target = DATA / "example_run.csv"
        target.unlink(missing_ok=True)
        subprocess.run([*flexflip, "export", str(run), "--csv", str(target)], env=env, check=True)


def write_finger() -> None:
    import cv2

    rng = np.random.default_rng(4)
    k = np.array([K_PER_MPA * p for p in PRESSURES_MPA]) * (1 + rng.normal(0.0, 0.02, len(PRESSURES_MPA)))
    rows = ["p_mpa,curvature_per_mm"] + [f"{p:.3f},{c:.6f}" for p, c in zip(PRESSURES_MPA, k)]
    (DATA / "curvature.csv").write_text("\n".join(rows) + "\n")
    folder = DATA / "finger_images"
    folder.mkdir(exist_ok=True)
    for i, p in enumerate(PRESSURES_MPA):
        radius_px = 1.0 / (K_PER_MPA * p) / MM_PER_PX
        img = np.full((480, 640), 255, np.uint8)
        # An arc of the finger's length (the base at the left, curling up), 8 px thick.
        length_px = 0.8 * np.pi * min(radius_px, 160.0)
        sweep_deg = np.degrees(length_px / radius_px)
        centre = (120, int(round(420 - radius_px)))
        cv2.ellipse(img, centre, (int(round(radius_px)), int(round(radius_px))), 0, 90 - sweep_deg, 90,
                    0, thickness=8, lineType=cv2.LINE_AA)
        assert cv2.imwrite(str(folder / f"finger_{i + 1}_{p:.2f}mpa.png"), img)


def write_frame() -> None:
    from PIL import Image
    from test_vision_camera import distort
    from vision_render import look_at, render_tag

    from flexflip_cli.profile import load_profile
    from flexflip_cli.vision.config import CameraConfig

    prof = load_profile(ROOT / "hardware_profiles" / "paper_ur10.toml")
    cam, tag = prof.section("camera"), prof.section("tag")
    lens = CameraConfig.from_mapping(cam)
    truth = look_at(**FRAME_LOOK_AT)
    ideal = render_tag(int(tag["id"]), float(tag["size_mm"]), truth,
                       (lens.fx, lens.fy, lens.cx, lens.cy, lens.width, lens.height), noise_sigma=1.0)
    Image.fromarray(distort(ideal, lens)).save(DATA / "frame.png")
    (DATA / "frame_pose.json").write_text(json.dumps({
        "about": "T_cam_tag of data/frame.png: tag 0 of hardware_profiles/paper_ur10.toml, rendered "
                 "through that profile's camera (intrinsics and distortion)",
        "t_cam_tag_mm": list(truth.t_mm), "R_cam_tag": truth.matrix()[:3, :3].tolist()}, indent=2) + "\n")


def write_planted_hand() -> None:
    """paper_ur10.toml with PLANTED_HAND's values and the mechanics outcome model (a text edit)."""
    import re

    text = (ROOT / "hardware_profiles" / "paper_ur10.toml").read_text()
    for key, value in PLANTED_HAND.items():
        text, n = re.subn(rf"^{key} = [0-9.]+( +)#.*$", rf"{key} = {value}\g<1># planted (the truth to recover)", text,
                          flags=re.M)
        assert n == 1, key
    text = text.replace('name = "paper_ur10"', 'name = "paper_ur10_planted_hand"', 1)
    text = text.replace('outcome_model = "surrogate"   # used only by --dry-run',
                        'outcome_model = "mechanics"   # used only by --dry-run', 1)
    head = ("# The paper's rig with a planted hand: the [hand] / [mechanics] values marked \"planted\" differ from\n"
            "# paper_ur10.toml's. A dry run of it is a recorded run whose truth is known, for\n"
            "# `flexflip calibrate-model RUN --profile hardware_profiles/paper_ur10.toml` to recover (README,\n"
            "# Mechanics). Written by tests/make_example_data.py.\n")
    (DATA / "planted_hand.toml").write_text(head + text)


if __name__ == "__main__":
    DATA.mkdir(exist_ok=True)
    write_grid()
    write_table_ii()
    write_recorded_run()
    write_finger()
    write_frame()
    write_planted_hand()
