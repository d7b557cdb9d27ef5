"""The vision commands: `tag` (a printable tag) and `locate` (the tag's pose in one image).

Exit codes: 0 done; 1 `locate` found no usable tag in the image (one line on stderr);
2 bad input (options, files, profile), nothing written.
"""

from __future__ import annotations

import json
from pathlib import Path

import typer

from flexflip_cli.errors import FlexflipError, LocalizationError


def _fail(exc: FlexflipError, code: int | None = None) -> typer.Exit:
    typer.echo(f"flexflip: error: {exc}", err=True)
    return typer.Exit(exc.exit_code if code is None else code)


def tag_command(
    tag_id: int = typer.Option(..., "--id", help="Tag id within the family."),
    size_mm: float = typer.Option(..., "--size-mm", help="Edge of the black square (mm)."),
    out: Path = typer.Option(..., "--out", "-o", help="Output file: .png (DPI recorded) or .pdf."),
    dpi: float = typer.Option(300.0, "--dpi", help="Print resolution asked for (adjusted slightly for exact scale)."),
    family: str = typer.Option("tag36h11", "--family", help="tag36h11, tag25h9 or tag16h5."),
    as_json: bool = typer.Option(False, "--json", help="Print what was written as one JSON object."),
) -> None:
    """Write a printable AprilTag at exact scale, canonical orientation, with a caption."""
    from flexflip_cli.vision.tagprint import make_tag_sheet, write_tag_sheet

    try:
        sheet = make_tag_sheet(tag_id, size_mm, dpi=dpi, family=family)
        write_tag_sheet(sheet, out)
    except FlexflipError as exc:
        raise _fail(exc) from None
    if as_json:
        typer.echo(json.dumps({"out": str(out), "family": family, "id": tag_id, "size_mm": size_mm, "dpi": sheet.dpi,
                               "mm_per_px": sheet.mm_per_px}))
        return
    typer.echo(f"wrote {out}: {family} id {tag_id}, black square {size_mm:g} mm at {sheet.dpi:.2f} dpi")


def locate_command(
    image: Path = typer.Option(..., "--image", help="One raw camera frame (undistorted with the profile's intrinsics)."),
    profile: Path = typer.Option(..., "--profile", "-p", help="Hardware profile with [camera] and [tag] tables."),
    as_json: bool = typer.Option(False, "--json", help="Print JSON instead of text."),
) -> None:
    """Print the tag's pose in one image: tag_id, t_cam_tag_m, R_cam_tag, tip_cam_m."""
    from flexflip_cli.vision.config import load_vision_tables
    from flexflip_cli.vision.localize import locate_in_image

    try:
        camera, tag = load_vision_tables(profile)
        seen = locate_in_image(image, tag, camera)
    except LocalizationError as exc:
        raise _fail(exc, 1) from None
    except FlexflipError as exc:
        raise _fail(exc) from None
    if as_json:
        data = seen.as_json()
        data["distance_mm"] = round(seen.distance_mm, 3)
        typer.echo(json.dumps(data, indent=2))
        return
    t = ", ".join(f"{v:.4f}" for v in seen.t_cam_tag_m)
    tip = ", ".join(f"{v:.4f}" for v in seen.tip_cam_m)
    typer.echo(f"tag {tag.family} id {seen.tag_id}: {seen.distance_mm:.1f} mm from the camera, "
               f"decision margin {seen.decision_margin:.1f}")
    typer.echo(f"t_cam_tag_m = [{t}]")
    typer.echo("R_cam_tag = [" + "; ".join(" ".join(f"{v:+.5f}" for v in row) for row in seen.R_cam_tag) + "]")
    typer.echo(f"tip_cam_m = [{tip}]")
