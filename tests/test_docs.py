"""The Python blocks of the `docs/` pages run as written; the relative links of README and docs resolve."""

from __future__ import annotations

import re
import warnings
from pathlib import Path

import pytest

from etmpc_gym.errors import GuaranteeWarning

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
PAGES = sorted((ROOT / "docs").glob("*.md"))
FENCE = re.compile(r"^```.*?^```", flags=re.DOTALL | re.MULTILINE)
LINK = re.compile(r"!?\[[^\]]*\]\(([^)\s]+)\)")


def _python_blocks(path: Path) -> list[str]:
    return re.findall(r"^```python\n(.*?)^```", path.read_text(), flags=re.DOTALL | re.MULTILINE)


BLOCKS = [(page, index, code) for page in PAGES for index, code in enumerate(_python_blocks(page))]


def _slug(heading: str) -> str:
    """GitHub's anchor of a heading: lower case, punctuation dropped, spaces as hyphens."""
    text = re.sub(r"[^\w\- ]", "", heading.strip().lower())
    return text.replace(" ", "-")


def _anchors(path: Path) -> set[str]:
    anchors: set[str] = set()
    seen: dict[str, int] = {}
    for line in FENCE.sub("", path.read_text()).splitlines():
        match = re.match(r"#{1,6} (.+)", line)
        if match:
            slug = _slug(match.group(1))
            count = seen.get(slug, 0)
            seen[slug] = count + 1
            anchors.add(slug if count == 0 else f"{slug}-{count}")
    return anchors


def _links(path: Path) -> list[str]:
    return LINK.findall(FENCE.sub("", path.read_text()))


def test_the_docs_have_python_blocks() -> None:
    pages = {page.name for page, _, _ in BLOCKS}
    assert {"environments.md", "nmpc.md", "learned.md", "cli.md"} <= pages


@pytest.mark.parametrize(
    ("page", "index", "code"), BLOCKS, ids=[f"{page.name}-{index}" for page, index, _ in BLOCKS]
)
def test_docs_block_runs(page: Path, index: int, code: str, tmp_path, monkeypatch) -> None:
    monkeypatch.chdir(tmp_path)
    # As the README's blocks: each on its own, with its own imports, and without a warning the text does not
    # prepare for ("guarantee void" included).
    namespace: dict = {"__name__": "__docs__"}
    with warnings.catch_warnings():
        warnings.simplefilter("error", GuaranteeWarning)
        exec(compile(code, f"{page.name} block {index}", "exec"), namespace)


def _broken_links(path: Path) -> list[str]:
    broken = []
    for target in _links(path):
        if re.match(r"[a-z][a-z0-9+.-]*:", target):  # https:, mailto:, ...
            continue
        file, _, anchor = target.partition("#")
        linked = (path.parent / file).resolve() if file else path
        if not linked.exists():
            broken.append(f"{target}: no such file")
        elif anchor and linked.suffix == ".md" and anchor not in _anchors(linked):
            broken.append(f"{target}: no heading with that anchor")
    return broken


@pytest.mark.parametrize("path", [README, *PAGES], ids=lambda path: path.name)
def test_every_relative_link_resolves(path: Path) -> None:
    assert not _broken_links(path), f"{path.name}: {_broken_links(path)}"


def test_the_link_check_finds_what_is_broken(tmp_path) -> None:
    (tmp_path / "other.md").write_text("# Its heading\n")
    page = tmp_path / "page.md"
    page.write_text(
        "# A title\n[ok](#a-title) [no](#b-title) [gone](missing.md) [there](other.md#its-heading)\n"
        "[not there](other.md#nope) [web](https://example.org)\n```\n[in code](y.md)\n```\n"
    )
    assert _broken_links(page) == [
        "#b-title: no heading with that anchor",
        "missing.md: no such file",
        "other.md#nope: no heading with that anchor",
    ]
    assert _slug("The benchmark's results file (schema `etmpc-bench-results/1`)") == (
        "the-benchmarks-results-file-schema-etmpc-bench-results1"
    )


def test_every_docs_page_is_linked_from_the_readme() -> None:
    linked = {(README.parent / target.partition("#")[0]).resolve() for target in _links(README)}
    assert not [page.name for page in PAGES if page.resolve() not in linked]


def test_the_readme_stays_short() -> None:
    assert len(README.read_text().splitlines()) <= 300, "README.md over 300 lines: move detail into docs/"
