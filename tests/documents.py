"""The documentation the tests read: README.md and the site's pages (docs/*.md), by path relative to the checkout."""

from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def pages() -> dict[str, str]:
    """``{"README.md": text, "docs/envs.md": text, ...}``: every page a user reads (the API pages are generated)."""
    found = {"README.md": (ROOT / "README.md").read_text()}
    for path in sorted((ROOT / "docs").glob("*.md")):
        found[str(path.relative_to(ROOT))] = path.read_text()
    return found


def all_text() -> str:
    """Every page's text, whitespace collapsed to single spaces (a sentence may wrap anywhere)."""
    return " ".join(" ".join(pages().values()).split())
