"""Every relative link and picture in the project's markdown resolves to a file in the
repository (README, EVALUATION, BENCHMARKS, CHANGELOG, docs/)."""

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = sorted([*ROOT.glob("*.md"), *(ROOT / "docs").glob("**/*.md")])
LINK = re.compile(r"\]\(([^)\s]+)\)|<img [^>]*src=\"([^\"]+)\"")


def _links(doc):
    text = doc.read_text()
    for match in LINK.finditer(text):
        target = match.group(1) or match.group(2)
        if re.match(r"^[a-z]+:", target) or target.startswith("#"):
            continue  # a URL or an anchor in the same page
        yield target.split("#")[0]


@pytest.mark.parametrize("doc", DOCS, ids=[d.name for d in DOCS])
def test_relative_links_resolve(doc):
    missing = [t for t in _links(doc) if not (doc.parent / t).resolve().exists()]
    assert not missing, f"{doc.name}: {missing}"
    assert all((doc.parent / t).resolve().is_relative_to(ROOT) for t in _links(doc)), \
        f"{doc.name} points outside the repository"


def test_the_pages_link_their_pictures():
    assert sum(1 for d in DOCS for t in _links(d) if t.endswith(".png")) >= 5


# The pages a user reads first: README and docs/. Every repository path they name in
# `code` exists, and none points outside the repository (../shared/..., /abs/...; devices
# such as /dev/zero are not folders).
USER_PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
TOP_FOLDERS = ("runtime", "neuralmls", "training", "exporters", "tests", "docs", "blender_addon",
               "fuzz", "tools", "web")
ROOT_FILES = ("README.md", "CHANGELOG.md", "EVALUATION.md", "BENCHMARKS.md", "pyproject.toml",
              "Makefile")
CODE = re.compile(r"`([^`\n]+)`")


def _named_paths(doc):
    """Repository paths a page names in inline code (``runtime/lock.py``, ``docs/``, ...):
    a span of one word whose first part is a top-level folder, or a root file's name."""
    for span in CODE.findall(doc.read_text()):
        span = span.strip().rstrip(":,.")
        if " " in span or any(c in span for c in "*<>{}$()"):
            continue
        first = span.split("/", 1)[0]
        if (first in TOP_FOLDERS and "/" in span) or span in ROOT_FILES:
            yield span


def test_the_pages_have_named_paths():
    assert sum(1 for d in USER_PAGES for _ in _named_paths(d)) >= 20


def _generated(path):
    """Whether ``path`` is one the repository ignores (.gitignore: what make, the tests or
    make fuzz write, such as fuzz/work/), so it need not exist in a checkout."""
    import subprocess
    try:
        return subprocess.run(["git", "check-ignore", "-q", "--no-index", path], cwd=ROOT,
                              capture_output=True, timeout=60).returncode == 0
    except (OSError, subprocess.SubprocessError):  # no git: every named path must exist
        return False


@pytest.mark.parametrize("doc", USER_PAGES, ids=[d.name for d in USER_PAGES])
def test_named_repository_paths_exist(doc):
    missing = [p for p in _named_paths(doc) if not (ROOT / p).exists() and not _generated(p)]
    assert not missing, f"{doc.name} names paths the repository does not hold: {missing}"


@pytest.mark.parametrize("doc", USER_PAGES, ids=[d.name for d in USER_PAGES])
def test_no_page_points_outside_the_repository(doc):
    text = doc.read_text()
    outside = [s for s in CODE.findall(text) if re.match(r"\s*(\.\./|/(?!dev/)[a-z])", s)]
    outside += re.findall(r"\S*\.\./shared\S*", text)
    assert not outside, f"{doc.name} points outside the repository: {outside}"
