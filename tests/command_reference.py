"""docs/reference/commands.md, rendered from the CLI itself: every visible command, its summary,
its arguments and options with their help. `python tests/command_reference.py` rewrites the page;
tests/test_docs.py fails while the page and the CLI differ.
"""

from __future__ import annotations

import sys
from pathlib import Path

import typer

ROOT = Path(__file__).resolve().parents[1]
PAGE = ROOT / "docs" / "reference" / "commands.md"

HEAD = """# Every command

Rendered from the command line itself (`python tests/command_reference.py`; a test fails while
this page and the CLI differ). `flexflip COMMAND -h` prints the same at a terminal. Exit codes:
[exit codes](exit-codes.md).
"""


def _cell(text: str) -> str:
    return " ".join(text.split()).replace("|", "\\|")


def _default(param) -> str:
    value = param.default
    if callable(value) or value is None or isinstance(value, (list, tuple)) and not value:
        return ""
    if isinstance(value, bool):
        return "on" if value else ""
    if isinstance(value, (int, float, str)):
        return f"`{value}`"
    return ""


def _command(path: str, cmd) -> list[str]:
    out = [f"## `{path}`", ""]
    if cmd.help:
        out += [cmd.help.strip().split("\n\n")[0].replace("\n", " ").strip(), ""]
    args = [p for p in cmd.params if p.param_type_name == "argument"]
    opts = [p for p in cmd.params if p.param_type_name == "option" and not p.hidden]
    if args:
        out.append("Arguments: " + ", ".join(f"`{(p.metavar or p.name).upper()}`" + ("…" if p.nargs == -1 else "")
                                             for p in args) + ".")
        out.append("")
    if opts:
        out += ["| option | help | default |", "|---|---|---|"]
        for p in opts:
            names = ", ".join(f"`{o}`" for o in [*p.opts, *p.secondary_opts])
            out.append(f"| {names} | {_cell(p.help or '')} | {_default(p)} |")
        out.append("")
    return out


def render() -> str:
    from flexflip_cli.cli import app

    root = typer.main.get_command(app)
    lines = [HEAD]

    def walk(group, prefix: str) -> None:  # typer's own click: groups are the commands with `commands`
        for name in sorted(group.commands):
            cmd = group.commands[name]
            if cmd.hidden:
                continue
            if hasattr(cmd, "commands"):
                walk(cmd, f"{prefix} {name}")
            else:
                lines.extend(_command(f"{prefix} {name}", cmd))

    walk(root, "flexflip")
    return "\n".join(lines).rstrip() + "\n"


if __name__ == "__main__":
    PAGE.write_text(render())
    sys.stdout.write(f"wrote {PAGE}\n")
