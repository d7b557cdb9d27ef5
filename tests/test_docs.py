"""The documentation: README short and pointing at pages that exist, the site's navigation
complete, and the command reference the CLI's own."""

from __future__ import annotations

import re

from command_reference import PAGE, render
from helpers import ROOT

DOCS = ROOT / "docs"


def _nav_pages() -> list[str]:
    """The pages mkdocs.yml's nav lists (its `- Title: page.md` lines)."""
    return re.findall(r":\s*([\w/.-]+\.md)\s*$", (ROOT / "mkdocs.yml").read_text(), re.M)


def test_readme_is_short_and_its_links_reach_pages():
    text = (ROOT / "README.md").read_text()
    assert len(text.splitlines()) <= 300
    links = re.findall(r"\]\(([^)#]+)", text)
    assert links, "README points at the docs"
    for link in links:
        assert (ROOT / link).is_file(), link


def test_the_site_lists_every_page_and_every_page_exists():
    nav = _nav_pages()
    assert len(nav) == len(set(nav))
    on_disk = sorted(str(p.relative_to(DOCS)) for p in DOCS.rglob("*.md"))
    assert sorted(nav) == on_disk
    for page in on_disk:  # links between pages land on pages
        for link in re.findall(r"\]\(([^)#:]+\.md)", (DOCS / page).read_text()):
            assert ((DOCS / page).parent / link).resolve().is_file(), (page, link)


def test_the_command_reference_is_the_clis_own():
    """docs/reference/commands.md is rendered from the CLI; after a change to a command,
    `python tests/command_reference.py` rewrites it."""
    assert PAGE.read_text() == render(), "run: python tests/command_reference.py"
    for name in ("sweep", "fit", "status", "theory map", "worker"):
        assert f"## `flexflip {name}`" in PAGE.read_text()
