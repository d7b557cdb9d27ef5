"""Fig. 3a/3b and Fig. 6 as a reader sees them: print width, fonts, panels, colour bars, the view drawn."""

from __future__ import annotations

import functools
from pathlib import Path

import numpy as np
import pytest
import typer
from typer.testing import CliRunner

from flexflip_cli.cli_theory import theory_app
from flexflip_cli.mechanics.elastica import solve_grid
from flexflip_cli.mechanics.maps import law_paths, map_figure, map_values, paths_figure
from tests.discrete_elastica import local_minima
from tests.figure_checks import png_size_px, svg_font_sizes_pt, svg_texts, svg_width_in

EXAMPLE = Path(__file__).resolve().parents[1] / "flexflip_cli" / "mechanics" / "example_profile_tables.toml"


def _app() -> typer.Typer:
    app = typer.Typer()
    app.add_typer(theory_app, name="theory")
    app.command("noop")(lambda: None)
    return app


@pytest.mark.parametrize(("width", "inches"), [("single", 3.5), ("double", 7.2)])
def test_map_figure_files_at_print_width_with_panel_labels(tmp_path: Path, width: str, inches: float) -> None:
    r = CliRunner().invoke(_app(), ["theory", "map", "--nx", "41", "--nz", "21", "--out", str(tmp_path / "m.csv"),
                                    "--plot", str(tmp_path / "fig3.png"), "--width", width])
    assert r.exit_code == 0, r.output
    svg = tmp_path / "fig3.svg"
    assert svg_width_in(svg) == pytest.approx(inches, abs=0.01)
    assert png_size_px(tmp_path / "fig3.png")[0] == pytest.approx(inches * 300, abs=2)
    assert min(svg_font_sizes_pt(svg)) >= 7.0
    texts = svg_texts(svg)
    assert "(a)" in texts and "(b)" in texts


@pytest.mark.slow
def test_paths_figure_files_at_print_width(tmp_path: Path) -> None:
    r = CliRunner().invoke(_app(), ["theory", "paths", "--profile", str(EXAMPLE), "--plot", str(tmp_path / "fig6.svg"),
                                    "--width", "double"])
    assert r.exit_code == 0, r.output
    svg = tmp_path / "fig6.svg"
    assert svg_width_in(svg) == pytest.approx(7.2, abs=0.01) and (tmp_path / "fig6.png").exists()
    assert min(svg_font_sizes_pt(svg)) >= 7.0
    texts = svg_texts(svg)
    assert any(t.startswith("configs. 1–5:") for t in texts) and "1" in texts and "5" in texts
    assert "finger #2 tip at 0 MPa" in texts and "branch boundary" in texts  # the legend


def _colour_bars_match_their_axes(fig) -> int:
    fig.canvas.draw()
    checked = 0
    for ax in fig.axes:
        for child in ax.child_axes:
            a, c = ax.get_window_extent(), child.get_window_extent()
            assert c.height == pytest.approx(a.height, rel=0.01) and c.y0 == pytest.approx(a.y0, abs=1.0)
            checked += 1
    return checked


@pytest.mark.slow
def test_colour_bars_are_the_height_of_their_axes() -> None:
    x, z = np.meshgrid(np.linspace(-1, 1, 41), np.linspace(0, 1, 21), indexing="ij")
    grid = solve_grid(x, z)
    for width in ("single", "double"):
        assert _colour_bars_match_their_axes(map_figure(grid, "least", width)) == 2
    from flexflip_cli.cli_theory import load_mechanics_config

    cfg = load_mechanics_config(EXAMPLE)
    assert _colour_bars_match_their_axes(paths_figure(cfg, law_paths(cfg))) == 1


def test_fig6_is_in_the_papers_orientation_and_its_map_covers_the_paths() -> None:
    from flexflip_cli.cli_theory import load_mechanics_config

    cfg = load_mechanics_config(EXAMPLE)
    paths = law_paths(cfg)
    fig = paths_figure(cfg, paths)
    ax = fig.axes[0]
    # As the tip flexes the strip (after it leaves the table) it moves left: towards finger #1 at 0.
    red = [ln for ln in ax.lines if ln.get_color() == "red" and ln.get_linestyle() == "-" and len(ln.get_xdata()) > 2]
    assert len(red) == len(paths)
    for ln in red:
        h = np.asarray(ln.get_xdata())
        assert h[-1] < h[0]
    lo, hi = ax.get_ylim()
    assert hi >= max(lp.z_mm for lp in paths)
    from matplotlib.collections import QuadMesh

    mesh = next(c for c in ax.collections if isinstance(c, QuadMesh))
    coords = mesh.get_coordinates()
    top = max(max(float(np.max(lp.path.z_mm)) for lp in paths), max(lp.z_mm for lp in paths))
    assert coords[..., 1].max() >= top
    assert coords[..., 0].min() <= min(float(np.min(cfg.flexed_length_mm - lp.path.x_mm)) for lp in paths)
    assert coords[..., 0].max() >= max(float(np.max(cfg.flexed_length_mm - lp.path.x_mm)) for lp in paths)


def test_least_view_draws_the_least_energy_shape_and_the_s_view_the_s_from_flat() -> None:
    # (0.3, 0.6): the S from flat reaches here at 13.7 R_f/L, the C on the table holds 3.58.
    grid = solve_grid(np.array([0.3]), np.array([0.6]))
    ref = local_minima(0.3, 0.6)
    least, _, _ = map_values(grid, "least")
    from_flat, _, label = map_values(grid, "s-from-flat")
    assert least[0] == pytest.approx(ref[0].energy, abs=10 * ref[0].error + 1e-9)
    s_ref = [m for m in ref if m.branch == "s_curve"]
    assert s_ref and from_flat[0] == pytest.approx(s_ref[0].energy, abs=10 * s_ref[0].error + 1e-9)
    assert label[0] == -1


@pytest.mark.parametrize("args", [["--view", "other"], ["--width", "9in"], ["--plot", "nowhere/f.png"]])
def test_map_bad_figure_options_exit_2_and_write_nothing(tmp_path: Path, args: list[str]) -> None:
    out = tmp_path / "m.csv"
    r = CliRunner().invoke(_app(), ["theory", "map", "--nx", "5", "--nz", "3", "--out", str(out), *args])
    assert r.exit_code == 2 and r.stderr.count("\n") == 1 and not out.exists()


def test_a_figure_is_written_whole_or_not_at_all(tmp_path, monkeypatch):
    """A write that fails half-way (the SVG after the PNG) leaves neither file nor a partial one."""
    from matplotlib.figure import Figure

    from flexflip_cli.errors import StorageError
    from flexflip_cli.mechanics.figstyle import new_figure, save

    fig = new_figure("single", 0.6)
    fig.subplots().plot([0, 1], [0, 1])
    real = Figure.savefig

    def failing(self, fname, *args, **kwargs):
        if kwargs.get("format") == "svg":
            raise OSError(28, "No space left on device")
        return real(self, fname, *args, **kwargs)

    monkeypatch.setattr(Figure, "savefig", failing)
    with pytest.raises(StorageError, match="disk is full"):
        save(fig, tmp_path / "fig3.png")
    assert list(tmp_path.iterdir()) == []
    monkeypatch.setattr(Figure, "savefig", real)
    png, svg = save(fig, tmp_path / "fig3.png")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["fig3.png", "fig3.svg"]
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and svg.read_text().lstrip().startswith("<?xml")


@functools.cache
def _figures() -> tuple:
    """Every mechanics figure at both widths (and both views of the maps), drawn once."""
    from flexflip_cli.cli_theory import load_mechanics_config
    from flexflip_cli.mechanics.finger import curvature_figure, fit_curvature, read_curvature_csv

    x, z = np.meshgrid(np.linspace(-1, 1, 41), np.linspace(0, 1, 21), indexing="ij")
    grid = solve_grid(x, z)
    cfg = load_mechanics_config(Path(__file__).resolve().parents[1] / "hardware_profiles" / "paper_ur10.toml")
    paths = law_paths(cfg)
    p, k = read_curvature_csv(Path(__file__).resolve().parents[1] / "data" / "curvature.csv")
    out = []
    for width in ("single", "double"):
        for view in ("s-from-flat", "least"):
            out.append((f"map {view} {width}", map_figure(grid, view, width)))
        out.append((f"paths {width}", paths_figure(cfg, paths, width)))
        out.append((f"curvature {width}", curvature_figure(p, k, fit_curvature(p, k), width)))
    return tuple(out)


@pytest.mark.slow
def test_no_label_of_any_figure_overlaps_another_or_leaves_its_place() -> None:
    from tests.figure_checks import layout_problems

    problems = {name: layout_problems(fig) for name, fig in _figures()}
    assert {name: found for name, found in problems.items() if found} == {}


def test_every_line_style_and_marker_of_the_maps_is_in_a_legend() -> None:
    for name, fig in _figures():
        if name.startswith("curvature"):
            continue
        styles = {(ln.get_color(), ln.get_linestyle() if len(ln.get_xdata()) > 1 else "none", ln.get_marker())
                  for ax in fig.axes for ln in ax.lines}
        legend = {(h.get_color(), h.get_linestyle(), h.get_marker()) for lg in fig.legends for h in lg.legend_handles}
        legend_kinds = {(c, s) for c, s, _ in legend} | {(c, m) for c, _, m in legend}
        for colour, style, marker in styles:
            assert (colour, style) in legend_kinds or (colour, marker) in legend_kinds, (name, colour, style, marker)
        # The branch boundaries are contour lines: dashed white, in the legend.
        assert ("white", "--") in legend_kinds, name
