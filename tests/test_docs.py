"""The documentation site builds without warnings, and the pictures it and the README show exist."""

import re
from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]
DOCS = REPO_ROOT / "docs"


def test_sphinx_builds_without_warnings(tmp_path: Path) -> None:
    pytest.importorskip("myst_parser", reason="the docs extra is not installed (pip install -e '.[docs]')")
    pytest.importorskip("sphinx_rtd_theme", reason="the docs extra is not installed (pip install -e '.[docs]')")
    from sphinx.cmd.build import build_main

    # -W: every warning (a broken link, image, toctree entry or docstring) fails the build.
    status = build_main(["-W", "-q", "-b", "html", str(DOCS), str(tmp_path / "html"), "-d", str(tmp_path / "doctrees")])
    assert status == 0
    api = (tmp_path / "html" / "api.html").read_text()
    assert 'id="sb3_dvpmc.DVPMC"' in api  # autodoc found the classes
    assert 'id="sb3_dvpmc.zoo.sample_dvpmc_params"' in api


def test_readme_opens_with_a_small_gif() -> None:
    first_lines = (REPO_ROOT / "README.md").read_text().splitlines()[:4]
    images = [m.group(1) for line in first_lines for m in re.finditer(r"!\[[^\]]*\]\(([^)]+\.gif)\)", line)]
    assert len(images) == 1
    gif = REPO_ROOT / images[0]
    assert gif.read_bytes()[:6] in (b"GIF87a", b"GIF89a")
    assert gif.stat().st_size < 2 * 1024 * 1024


def test_every_picture_referenced_by_the_docs_exists() -> None:
    for page in DOCS.glob("*.md"):
        for target in re.findall(r"!\[[^\]]*\]\(([^)]+)\)", page.read_text()):
            assert (page.parent / target).is_file(), f"{page.name} shows {target}, which does not exist"


def test_sources_are_cited_by_their_authors_not_by_a_file_number() -> None:
    # "seed 000" or "the seed's" named our own copies of the papers, which no reader can look up.
    pattern = re.compile(r"\bseed 00\d\b|\bthe seed's\b|\bseed paper\b", re.IGNORECASE)
    files = [REPO_ROOT / "README.md", *DOCS.glob("*.md"), *(REPO_ROOT / "hyperparams").glob("*.yml")]
    files += [*(REPO_ROOT / "sb3_dvpmc").rglob("*.py"), *(REPO_ROOT / "tests").glob("*.py")]
    offenders = [
        f"{path.relative_to(REPO_ROOT)}:{number}"
        for path in files
        if path.name != "test_docs.py"
        for number, line in enumerate(path.read_text().splitlines(), 1)
        if pattern.search(line)
    ]
    assert not offenders, offenders
