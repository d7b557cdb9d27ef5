"""theory point / map / paths and calibrate-finger through a typer app, plus finger and simulator laws."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import typer
from typer.testing import CliRunner

from flexflip_cli.cli_theory import calibrate_finger, theory_app
from flexflip_cli.errors import ProfileError
from flexflip_cli.mechanics.elastica import solve_point
from flexflip_cli.mechanics.finger import FingerGeometry, curvature_from_image, fit_curvature
from flexflip_cli.mechanics.simulator import MechanicsConfig, MechanicsOutcome

EXAMPLE = Path(__file__).resolve().parents[1] / "flexflip_cli" / "mechanics" / "example_profile_tables.toml"


def _app() -> typer.Typer:
    app = typer.Typer()
    app.add_typer(theory_app, name="theory")
    app.command("calibrate-finger")(calibrate_finger)
    return app


def test_point_json_keys_and_values() -> None:
    r = CliRunner().invoke(_app(), ["theory", "point", "--x", "0.5", "--z", "0.3", "--json"])
    assert r.exit_code == 0, r.output
    d = json.loads(r.stdout)
    assert list(d) == ["energy", "fx", "fz", "force", "mu_min", "tip_angle_deg", "above_table", "branch", "s_from_flat"]
    sol = solve_point(0.5, 0.3)
    assert d["energy"] == pytest.approx(sol.energy) and d["branch"] == "c_on_table" and d["above_table"] is False
    # Above the S band the S from flat still reaches here, at more energy than the C on the table.
    s = d["s_from_flat"]
    assert list(s) == ["energy", "fx", "fz", "force", "mu_min", "tip_angle_deg"] and s["energy"] > d["energy"]


def test_point_json_of_the_s_band_and_of_a_taut_strip() -> None:
    d = json.loads(CliRunner().invoke(_app(), ["theory", "point", "--x", "0.8", "--z", "0.05", "--json"]).stdout)
    assert d["branch"] == "s_curve" and d["s_from_flat"]["energy"] == pytest.approx(d["energy"])
    # Folded back and pulled taut: a C free of the table whose μ_min is beyond a double.
    d = json.loads(CliRunner().invoke(_app(), ["theory", "point", "--x", "-0.99", "--z", "0.13", "--json"]).stdout)
    assert d["branch"] == "c_free" and d["mu_min"] is None and d["s_from_flat"] is None
    assert d["energy"] == pytest.approx(solve_point(-0.99, 0.13).energy, rel=1e-12)


def test_point_next_to_flat_where_the_strip_is_pulled_gets_its_c() -> None:
    """Z / √(1 − X) = 1.29: once "no equilibrium" (exit 2); the chain of rigid segments agrees."""
    from tests.discrete_elastica import local_minima

    r = CliRunner().invoke(_app(), ["theory", "point", "--x", "0.9999", "--z", "0.012915", "--json"])
    assert r.exit_code == 0, r.output
    d = json.loads(r.stdout)
    best = local_minima(0.9999, 0.012915)[0]
    assert d["branch"] == best.branch == "c_free" and d["above_table"] is True
    assert d["energy"] == pytest.approx(best.energy, abs=10.0 * best.error + 1e-10)
    # Pulled: the force on the strip points away from finger #1.
    assert d["fx"] > 0.0


@pytest.mark.parametrize("args", [["--x", "0.9", "--z", "0.6"], ["--x", "0.5", "--z", "-0.1"], ["--x", "nan", "--z", "0"]])
def test_point_outside_is_exit_2(args: list[str]) -> None:
    r = CliRunner().invoke(_app(), ["theory", "point", *args])
    assert r.exit_code == 2 and r.stderr.count("\n") == 1 and r.stderr.startswith("flexflip: error:")


def test_map_writes_csv_and_plot(tmp_path: Path) -> None:
    out, png = tmp_path / "m.csv", tmp_path / "m.png"
    r = CliRunner().invoke(_app(), ["theory", "map", "--nx", "21", "--nz", "11", "--out", str(out), "--plot", str(png)])
    assert r.exit_code == 0, r.output
    import pandas as pd

    df = pd.read_csv(out)
    assert len(df) == 21 * 11 and {"energy", "mu_min", "branch"} <= set(df.columns)
    assert png.stat().st_size > 1000


def test_map_bad_input_writes_nothing(tmp_path: Path) -> None:
    r = CliRunner().invoke(_app(), ["theory", "map", "--nx", "1", "--out", str(tmp_path / "m.csv")])
    assert r.exit_code == 2 and not (tmp_path / "m.csv").exists()
    r = CliRunner().invoke(_app(), ["theory", "map", "--out", str(tmp_path / "no" / "m.csv")])
    assert r.exit_code == 2


def test_paths_on_example_profile(tmp_path: Path) -> None:
    png = tmp_path / "p.png"
    r = CliRunner().invoke(_app(), ["theory", "paths", "--profile", str(EXAMPLE), "--plot", str(png)])
    assert r.exit_code == 0, r.output
    assert r.stdout.count("x=60") == 5 and png.exists()


def test_calibrate_finger_csv(tmp_path: Path) -> None:
    csv = tmp_path / "c.csv"
    p = np.linspace(0.05, 0.3, 6)
    csv.write_text("p_mpa,curvature_per_mm\n" + "".join(f"{a},{0.1 * a + 1e-4 * (-1) ** i}\n" for i, a in enumerate(p)))
    out = tmp_path / "k.json"
    r = CliRunner().invoke(_app(), ["calibrate-finger", "--csv", str(csv), "--out", str(out)])
    assert r.exit_code == 0, r.output
    d = json.loads(out.read_text())
    assert d["k_per_mpa"] == pytest.approx(0.1, rel=1e-2) and d["r2"] > 0.99
    assert CliRunner().invoke(_app(), ["calibrate-finger"]).exit_code == 2


def test_fit_curvature_recovers_slope() -> None:
    fit = fit_curvature(np.array([0.1, 0.2, 0.3]), np.array([0.012, 0.024, 0.036]))
    assert fit.k_per_mpa == pytest.approx(0.12) and fit.r2 == pytest.approx(1.0)


@pytest.mark.parametrize("radius_px", [60.0, 120.0])
def test_curvature_from_rendered_arc(radius_px: float) -> None:
    cv2 = pytest.importorskip("cv2")
    img = np.full((400, 400), 255, np.uint8)
    cv2.ellipse(img, (200, 300), (int(radius_px), int(radius_px)), 0, 200, 340, 0, thickness=14)
    k = curvature_from_image(img, mm_per_px=0.5)
    assert k == pytest.approx(1.0 / (radius_px * 0.5), rel=0.03)


def test_finger_tip_curls_towards_palm() -> None:
    g = FingerGeometry(100.0, 38.0, 41.5, 90.0, 0.117)
    x0, z0, a0 = g.tip_in_hand(2, 0.0)
    x1, z1, a1 = g.tip_in_hand(2, 0.3)
    assert x0 == pytest.approx(-38.0 - 100.0 / np.sqrt(2)) and a1 > a0 and x1 > x0 and z1 > z0
    xm, zm, _ = g.tip_in_hand(1, 0.0)
    assert (xm, zm) == (pytest.approx(-x0), pytest.approx(z0))


def _config(**mech: float) -> MechanicsConfig:
    import tomllib

    d = tomllib.loads(EXAMPLE.read_text())
    d["mechanics"].update(mech)
    return MechanicsConfig.from_mapping(d["hand"], d["mechanics"], d["strip"], d["regulators"]["p1_mpa"], d["regulators"]["p2_mpa"])


def test_config_validation_names_the_key() -> None:
    with pytest.raises(ProfileError, match="mechanics.compliance_mm: must be > 0"):
        _config(compliance_mm=0.0)
    with pytest.raises(ProfileError, match="regulators.p2_mpa"):
        import tomllib

        d = tomllib.loads(EXAMPLE.read_text())
        MechanicsConfig.from_mapping(d["hand"], d["mechanics"], d["strip"], 0.15, -1.0)


@pytest.mark.slow
def test_outcomes_cover_the_failure_modes_and_rise_with_stiffness() -> None:
    model = MechanicsOutcome(_config(position_noise_mm=0.0, angle_noise_deg=0.0, pressure_noise_mpa=0.0))
    rng = np.random.default_rng(0)
    assert model.decide(60, 150, 0, rng).failure_mode == "no_contact"
    assert model.decide(60, 110, 6, rng).failure_mode == "stuck_on_table"
    assert any(model.decide(90, z, 9, rng).failure_mode == "tip_not_pocketed" for z in range(112, 130))
    # Table II: validation trials on the paper's law (60, 127, 6.2) succeed more often on stiffer
    # paper; 400 trials per type separate 70 from 200 gsm by several standard errors.
    rates = []
    base = _config()
    for gsm in (70, 100, 200):
        m = MechanicsOutcome(base.with_paper(gsm))
        rng = np.random.default_rng(1)
        rates.append(np.mean([m.decide(60, 127, 6.2, rng).outcome == "success" for _ in range(400)]))
    assert rates[0] < rates[1] + 0.02 and rates[0] + 0.05 < rates[2]
    assert 0.7 < rates[0] and rates[2] < 0.99  # near the paper's 78.5 % and 93.8 %, not saturated


def _render_finger(cv2, radius_mm: float, length_mm: float, thickness_mm: float, mm_per_px: float,
                   round_ends: bool, seed: int) -> np.ndarray:
    """A thick finger bent to a circular arc (centreline radius, length) on a grey background, drawn
    with OpenCV as an anti-aliased filled annular sector (flat ends) or a thick polyline (round ends)."""
    rng = np.random.default_rng(seed)
    sweep = length_mm / radius_mm
    start = rng.uniform(0.0, 2 * np.pi)
    t = np.linspace(start, start + sweep, 600)
    r_px, half_px = radius_mm / mm_per_px, thickness_mm / 2 / mm_per_px
    # Centre the arc in a canvas just big enough for it.
    cx_rel, cz_rel = r_px * np.cos(t), r_px * np.sin(t)
    margin = 3 * half_px + 20
    w = int(np.ptp(cx_rel) + 2 * margin)
    h = int(np.ptp(cz_rel) + 2 * margin)
    ox, oy = margin - cx_rel.min(), margin - cz_rel.min()
    img = np.full((h, w), 205, np.uint8)
    shift = 4  # sub-pixel vertices (1/16 px)
    if round_ends:
        line = np.column_stack([ox + cx_rel, oy + cz_rel]) * 2**shift
        cv2.polylines(img, [line.round().astype(np.int32)], False, 55, int(round(2 * half_px)), cv2.LINE_AA, shift)
    else:
        outer = np.column_stack([ox + (r_px + half_px) * np.cos(t), oy + (r_px + half_px) * np.sin(t)])
        inner = np.column_stack([ox + (r_px - half_px) * np.cos(t), oy + (r_px - half_px) * np.sin(t)])[::-1]
        poly = np.vstack([outer, inner]) * 2**shift
        cv2.fillPoly(img, [poly.round().astype(np.int32)], 55, cv2.LINE_AA, shift)
    img = cv2.GaussianBlur(img, (5, 5), 1.0)
    noisy = img.astype(float) + rng.normal(0.0, 6.0, img.shape)
    return np.clip(noisy, 0, 255).astype(np.uint8)


FINGER_K_PER_MPA = 0.117  # the paper rig's estimate: R = 85 mm at 0.1 MPa (a 67° arc of 100 mm)
FINGER_PRESSURES = (0.05, 0.1, 0.15, 0.2, 0.3)


@pytest.mark.parametrize("round_ends", [False, True])
@pytest.mark.parametrize("p", FINGER_PRESSURES)
def test_centreline_curvature_of_a_thick_finger(p: float, round_ends: bool) -> None:
    cv2 = pytest.importorskip("cv2")
    radius = 1.0 / (FINGER_K_PER_MPA * p)
    img = _render_finger(cv2, radius, 100.0, 10.0, 0.25, round_ends, seed=int(p * 100))
    assert curvature_from_image(img, mm_per_px=0.25) == pytest.approx(1.0 / radius, rel=0.02)


@pytest.mark.parametrize(("thickness_mm", "mm_per_px"), [(10.0, 0.25), (14.0, 0.4), (6.0, 0.2)])
def test_calibrate_finger_images_recovers_k_through_the_cli(tmp_path: Path, thickness_mm: float, mm_per_px: float) -> None:
    cv2 = pytest.importorskip("cv2")
    images = tmp_path / "fingers"
    images.mkdir()
    for i, p in enumerate(FINGER_PRESSURES):
        img = _render_finger(cv2, 1.0 / (FINGER_K_PER_MPA * p), 100.0, thickness_mm, mm_per_px, i % 2 == 1, seed=i)
        cv2.imwrite(str(images / f"p{i}.png"), img)
    out = tmp_path / "k.json"
    r = CliRunner().invoke(_app(), ["calibrate-finger", "--images", str(images), "--mm-per-px", str(mm_per_px),
                                    "--pressures", ",".join(map(str, FINGER_PRESSURES)), "--out", str(out)])
    assert r.exit_code == 0, r.output
    d = json.loads(out.read_text())
    assert d["k_per_mpa"] == pytest.approx(FINGER_K_PER_MPA, rel=0.02) and d["r2"] > 0.99 and d["n"] == 5


@pytest.mark.parametrize(("width", "inches"), [("single", 3.5), ("double", 7.2)])
def test_calibrate_finger_plot_writes_fig4_at_print_width(tmp_path: Path, width: str, inches: float) -> None:
    from tests.figure_checks import png_size_px, svg_font_sizes_pt, svg_texts, svg_width_in

    csv = tmp_path / "c.csv"
    p = np.array([0.05, 0.1, 0.15, 0.2, 0.3])
    csv.write_text("p_mpa,curvature_per_mm\n" + "".join(f"{a},{0.117 * a * (1 + 0.01 * (-1) ** i)}\n" for i, a in enumerate(p)))
    r = CliRunner().invoke(_app(), ["calibrate-finger", "--csv", str(csv), "--plot", str(tmp_path / "fig4.png"), "--width", width])
    assert r.exit_code == 0, r.output
    png, svg = tmp_path / "fig4.png", tmp_path / "fig4.svg"
    assert svg_width_in(svg) == pytest.approx(inches, abs=0.01)
    assert png_size_px(png)[0] == pytest.approx(inches * 300, abs=2)
    sizes = svg_font_sizes_pt(svg)
    assert sizes and min(sizes) >= 7.0
    assert any("R²" in t for t in svg_texts(svg))


def test_calibrate_finger_images_without_a_scale_is_refused(tmp_path: Path) -> None:
    """Good images, no --mm-per-px: refused, not fitted at an assumed 1 mm per pixel."""
    cv2 = pytest.importorskip("cv2")
    images = tmp_path / "fingers"
    images.mkdir()
    for i, p in enumerate(FINGER_PRESSURES):
        cv2.imwrite(str(images / f"p{i}.png"), _render_finger(cv2, 1.0 / (FINGER_K_PER_MPA * p), 100.0, 10.0, 0.25, False, seed=i))
    out = tmp_path / "k.json"
    r = CliRunner().invoke(_app(), ["calibrate-finger", "--images", str(images),
                                    "--pressures", ",".join(map(str, FINGER_PRESSURES)), "--out", str(out)])
    assert r.exit_code == 2 and not out.exists()
    assert r.stderr.count("\n") == 1 and "--images needs --mm-per-px" in r.stderr


@pytest.mark.parametrize("args", [
    ["--csv", "missing.csv"],
    ["--images", "nodir", "--pressures", "0.1"],
    ["--csv", "c.csv", "--mm-per-px", "0"],
    ["--csv", "c.csv", "--width", "wide", "--plot", "f.png"],
    ["--csv", "c.csv", "--plot", "no/such/dir/f.png"],
    ["--images", "imgs", "--pressures", "0.1,0.2"],
    ["--images", "imgs", "--pressures", "0.1"],
    ["--images", "imgs", "--pressures", "0.1", "--mm-per-px", "-1"],
])
def test_calibrate_finger_bad_input_is_one_line_and_writes_nothing(tmp_path: Path, monkeypatch: pytest.MonkeyPatch, args: list[str]) -> None:
    monkeypatch.chdir(tmp_path)
    (tmp_path / "c.csv").write_text("p_mpa,curvature_per_mm\n0.1,0.0117\n0.2,0.0234\n")
    (tmp_path / "imgs").mkdir()
    (tmp_path / "imgs" / "a.png").write_bytes(b"not a png")
    before = sorted(p.name for p in tmp_path.rglob("*"))
    r = CliRunner().invoke(_app(), ["calibrate-finger", *args, "--out", "k.json"])
    assert r.exit_code == 2
    assert r.stderr.count("\n") == 1 and r.stderr.startswith("flexflip: error: ")
    assert sorted(p.name for p in tmp_path.rglob("*")) == before
