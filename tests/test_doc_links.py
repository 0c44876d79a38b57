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
