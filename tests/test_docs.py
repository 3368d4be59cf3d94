"""The front page and the docs site: README's relative links resolve, images stay small, and the site
builds with `mkdocs build --strict` (a broken link or a page outside the navigation fails it)."""

import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
MAX_PNG_BYTES = 300_000

# [text](target) and ![alt](target), with an optional "title"; <a href> and <img src> as HTML
MARKDOWN_LINK = re.compile(r"!?\[[^\]]*\]\(\s*<?([^)\s>]+)>?(?:\s+\"[^\"]*\")?\s*\)")
HTML_LINK = re.compile(r"""(?:href|src)\s*=\s*["']([^"']+)["']""")
FENCE = re.compile(r"^(```|~~~).*?^\1", re.S | re.M)
HTML_COMMENT = re.compile(r"<!--.*?-->", re.S)


def relative_links(markdown: str) -> list[str]:
    """The link targets of a Markdown text that point into the repository: no URL scheme, no
    pure #anchor; links inside code blocks and HTML comments are not links."""
    text = HTML_COMMENT.sub("", FENCE.sub("", markdown))
    text = re.sub(r"`[^`\n]*`", "", text)  # inline code
    targets = MARKDOWN_LINK.findall(text) + HTML_LINK.findall(text)
    return [t for t in targets if not re.match(r"^[a-zA-Z][a-zA-Z0-9+.-]*:", t) and not t.startswith("#")]


def unresolved(markdown_file: Path) -> list[str]:
    missing = []
    for target in relative_links(markdown_file.read_text()):
        path = target.split("#", 1)[0].split("?", 1)[0]
        if path and not (markdown_file.parent / path).exists():
            missing.append(target)
    return missing


def test_link_finder_sees_every_form_and_skips_code():
    text = (
        "[a](docs/a.md) ![b](img/b.png) [c](https://x.org/c) [d](#anchor) [e](docs/e.md#sec)\n"
        '<img src="docs/f.png"> `[g](not/a/link.md)`\n```\n[h](in/a/fence.md)\n```\n<!-- [i](hidden.md) -->\n'
    )
    assert relative_links(text) == ["docs/a.md", "img/b.png", "docs/e.md#sec", "docs/f.png"]


def test_a_missing_target_is_reported(tmp_path):
    (tmp_path / "there.md").write_text("# there")
    page = tmp_path / "README.md"
    page.write_text("[ok](there.md) [ok too](there.md#there) [broken](docs/gone.md) ![gone](gone.png)")
    assert unresolved(page) == ["docs/gone.md", "gone.png"]


def test_every_relative_link_in_readme_resolves():
    assert relative_links(README.read_text()), "README.md links to no file: the link finder is broken"
    assert unresolved(README) == []


def test_readme_is_a_front_page():
    lines = README.read_text().splitlines()
    assert len(lines) <= 200, f"README.md has {len(lines)} lines; detail goes to docs/"


def test_every_png_in_docs_is_under_300_kb():
    pngs = sorted((ROOT / "docs").rglob("*.png"))
    assert pngs, "docs/ holds no PNG"
    large = {str(p.relative_to(ROOT)): p.stat().st_size for p in pngs if p.stat().st_size > MAX_PNG_BYTES}
    assert not large, f"PNGs over {MAX_PNG_BYTES} bytes: {large}"


def mkdocs_available() -> bool:
    try:
        import material  # noqa: F401
        import mkdocs  # noqa: F401
    except ImportError:
        return False
    return True


@pytest.mark.skipif(not mkdocs_available(), reason="mkdocs-material is not installed (pip install -e '.[dev]')")
def test_mkdocs_build_strict(tmp_path):
    site = tmp_path / "site"
    build = subprocess.run(
        [sys.executable, "-m", "mkdocs", "build", "--strict", "--site-dir", str(site)],
        cwd=ROOT,
        capture_output=True,
        text=True,
    )
    assert build.returncode == 0, build.stdout + build.stderr
    assert (site / "index.html").exists()
    for page in ("algorithms/bc", "algorithms/fidelity", "results", "speed", "development"):
        assert (site / page / "index.html").exists(), page
    shutil.rmtree(site)
