"""What a user sees first: the version, bare `flexflip`, help texts, plan's violation list."""

from __future__ import annotations

import re
import tomllib

import pytest

from helpers import MOCK_PROFILE, ROOT, flexflip


def test_version_matches_the_package_metadata():
    r = flexflip("--version")
    version = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["version"]
    assert (r.returncode, r.stdout.strip(), r.stderr) == (0, f"flexflip {version}", "")


def test_bare_flexflip_shows_the_help_without_an_error_line():
    r = flexflip()
    assert r.returncode == 0 and "Usage: flexflip" in r.stdout and "plan" in r.stdout
    assert "error" not in r.stderr


@pytest.mark.parametrize(("args", "text"), [
    (["locate", "--help"], "Hardware profile with [camera] and [tag] tables."),
    (["theory", "paths", "--help"], "TOML with [hand], [mechanics], [strip], [regulators]"),
])
def test_help_texts_are_printed_as_written(args, text):
    r = flexflip(*args)
    assert r.returncode == 0
    assert text in re.sub(r"\s+", " ", r.stdout)


def test_flags_are_shown_without_a_type():
    r = flexflip("plan", "--help")
    assert r.returncode == 0 and "--json" in r.stdout and "<bool>" not in r.stdout


def test_plan_lists_every_violation(tmp_path):
    """README: a violation stops the command with exit 2 and `flexflip plan` lists them all."""
    low = tmp_path / "low.toml"
    low.write_text(MOCK_PROFILE.read_text().replace("min_tcp_height_mm = 105.0", "min_tcp_height_mm = 125.0"))
    r = flexflip("plan", "--profile", low)
    listed = [line for line in r.stderr.splitlines() if line.startswith("flexflip: violation: ")]
    total = int(re.search(r"flexflip: error: (\d+) pose/pressure limit violation", r.stderr).group(1))
    assert r.returncode == 2 and total > 20 and len(listed) == total


def _commands(group, prefix=()):
    """Every command of the CLI as (argv prefix, click command), groups included."""
    yield prefix, group
    for name, sub in getattr(group, "commands", {}).items():
        yield from _commands(sub, (*prefix, name))


def test_every_command_takes_h_and_shows_its_help_without_python_types():
    import typer
    from typer.testing import CliRunner

    from flexflip_cli.cli import app

    runner = CliRunner()
    commands = list(_commands(typer.main.get_command(app)))
    assert len(commands) > 20
    for argv, _ in commands:
        short, long = runner.invoke(app, [*argv, "-h"]), runner.invoke(app, [*argv, "--help"])
        assert short.exit_code == 0 and short.stdout == long.stdout and "Usage: flexflip" in short.stdout, argv
        types = re.findall(r"<(?:list\[)?(?:Path|path|str|int|float|bool)\]?>", short.stdout)
        assert not types, (argv, types)
    sweep = runner.invoke(app, ["sweep", "-h"]).stdout
    assert re.search(r"-p, --profile PATH\s", sweep) and re.search(r"--repeats INTEGER\s", sweep)
    assert re.search(r"^  RUNS\s+Validation runs", runner.invoke(app, ["table", "-h"]).stdout, re.M)


def test_the_command_list_gives_each_summary_whole():
    """Each command's line in `flexflip --help` is the first paragraph of its help, never cut."""
    import typer
    from typer.testing import CliRunner

    from flexflip_cli.cli import app

    for argv, group in _commands(typer.main.get_command(app)):
        if not getattr(group, "commands", None):
            continue
        text = CliRunner().invoke(app, [*argv, "--help"], env={"COLUMNS": "200"}).stdout
        listed = re.sub(r"\s+", " ", text.split("Commands:")[1])
        for name, command in group.commands.items():
            if command.hidden:
                assert f" {name} " not in listed  # another name of a listed command
                continue
            first = " ".join((command.short_help or command.help).split("\n\n")[0].split())
            assert f"{name} {first}" in listed, (argv, name)


def test_profile_and_out_have_their_short_forms_on_every_command():
    """-p is --profile and -o is --out wherever a command takes them."""
    import typer

    from flexflip_cli.cli import app

    seen = {"--profile": 0, "--out": 0}
    for argv, command in _commands(typer.main.get_command(app)):
        for param in getattr(command, "params", []):
            for long, short in (("--profile", "-p"), ("--out", "-o")):
                if long in getattr(param, "opts", []):
                    seen[long] += 1
                    assert short in param.opts, (argv, long)
    assert seen["--profile"] >= 8 and seen["--out"] >= 8


def test_shell_completion_completes_commands_and_options():
    import os
    import subprocess
    import sys

    script = flexflip("--show-completion", "bash")
    assert script.returncode == 0 and "complete -o default -F _flexflip_completion flexflip" in script.stdout
    env = {**os.environ, "PYTHONPATH": str(ROOT), "_FLEXFLIP_COMPLETE": "complete_bash"}
    words = {"flexflip sw": ["sweep"], "flexflip sweep --pro": ["--profile", "--progress"], "flexflip exc": ["exclude"]}
    for line, want in words.items():
        got = subprocess.run([sys.executable, "-m", "flexflip_cli"], capture_output=True, text=True,
                             env={**env, "COMP_WORDS": line, "COMP_CWORD": str(len(line.split()) - 1)})
        assert got.returncode == 0 and got.stdout.split() == want, (line, got.stdout, got.stderr)


def test_plan_adaptive_fits_80_columns():
    from helpers import invoke

    r = invoke("plan", "--adaptive", "--x", "50:70:10", "--z", "120:130:2", "--theta", "0:12:2")
    assert r.exit_code == 0, r.output
    lines = r.stdout.splitlines()
    adaptive = [i for i, line in enumerate(lines) if line.startswith("adaptive   ≈ ")]
    assert adaptive and lines[adaptive[0] + 1].startswith(" " * 11)  # wrapped under its own column
    assert max(len(line) for line in lines if not line.startswith("grid ")) <= 80


def test_tag_and_theory_paths_print_json(tmp_path):
    import json

    from helpers import PAPER_PROFILE, invoke

    r = invoke("tag", "--id", "3", "--size-mm", "32", "-o", tmp_path / "t.png", "--json")
    assert r.exit_code == 0, r.output
    doc = json.loads(r.stdout)
    assert (doc["out"], doc["id"], doc["family"], doc["size_mm"]) == (str(tmp_path / "t.png"), 3, "tag36h11", 32.0)
    assert doc["mm_per_px"] == pytest.approx(25.4 / doc["dpi"]) and (tmp_path / "t.png").is_file()
    text = invoke("theory", "paths", "-p", PAPER_PROFILE).stdout.splitlines()
    rows = json.loads(invoke("theory", "paths", "-p", PAPER_PROFILE, "--json").stdout)
    assert len(rows) == len(text) > 1
    for row, line in zip(rows, text):
        assert line.startswith(f"x={row['x_mm']:.0f} z={row['z_mm']:.0f} θ={row['theta_deg']:.1f}  ")
        assert f"table contact {row['table_contact_mm']:.1f} mm" in line
