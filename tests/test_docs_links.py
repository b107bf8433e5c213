"""The links of the README and docs/: every relative file they name exists, and every ``#anchor`` is a
heading of its target as GitHub renders it (lowercase, punctuation dropped, spaces to hyphens, repeats
numbered), so moving a section between files cannot leave a link pointing at nothing."""
from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = [ROOT / "README.md", ROOT / "environment.md", *sorted((ROOT / "docs").glob("*.md")), ROOT / "bench" / "README.md"]
LINK = re.compile(r"\]\(([^)\s]+)\)")
FENCE = re.compile(r"^```.*?^```", re.S | re.M)


def github_slug(heading: str) -> str:
    text = re.sub(r"[^\w\- ]", "", heading.strip().lower())
    return text.replace(" ", "-")


def anchors(path: Path) -> set[str]:
    seen: dict[str, int] = {}
    out = set()
    for line in FENCE.sub("", path.read_text(encoding="utf-8")).splitlines():
        m = re.match(r"#{1,6}\s+(.*)", line)
        if not m:
            continue
        slug = github_slug(m.group(1))
        n = seen.get(slug, 0)
        seen[slug] = n + 1
        out.add(slug if n == 0 else f"{slug}-{n}")
    return out


def test_github_slug_of_a_heading_with_a_time():
    assert github_slug("Test-time adaptation on the drive's own video (rule written down 2026-12-23 23:39 UTC)") == \
        "test-time-adaptation-on-the-drives-own-video-rule-written-down-2026-12-23-2339-utc"
    assert github_slug("The decoder's activation: a floor at 31 m") == "the-decoders-activation-a-floor-at-31-m"


def broken_links(doc: Path) -> list[str]:
    """The relative links of ``doc`` whose file or heading is not there."""
    broken = []
    for target in LINK.findall(FENCE.sub("", doc.read_text(encoding="utf-8"))):
        if re.match(r"[a-z]+:", target):  # http:, https:, mailto:
            continue
        path, _, anchor = target.partition("#")
        dest = (doc.parent / path).resolve() if path else doc
        if not dest.exists():
            broken.append(f"{target}: no file {path}")
        elif anchor and dest.suffix == ".md" and anchor not in anchors(dest):
            broken.append(f"{target}: no heading #{anchor} in {dest.name}")
    return broken


def test_broken_links_are_found(tmp_path):
    (tmp_path / "other.md").write_text("# Other\n\n## A section (2026-12-23 23:39 UTC)\n\n## A section (2026-12-23 23:39 UTC)\n")
    doc = tmp_path / "doc.md"
    doc.write_text("# Top\n[ok](#top) [ok](other.md#a-section-2026-12-23-2339-utc-1) [web](https://example.org/x#y)\n"
                   "[bad](#nowhere) [bad](other.md#a-section-2) [bad](missing.md)\n```\n[in code](#ignored)\n```\n")
    assert broken_links(doc) == ["#nowhere: no heading #nowhere in doc.md",
                                 "other.md#a-section-2: no heading #a-section-2 in other.md",
                                 "missing.md: no file missing.md"]


@pytest.mark.parametrize("doc", [d for d in DOCS if d.is_file()], ids=lambda d: str(d.relative_to(ROOT)))
def test_relative_links_and_anchors_resolve(doc):
    broken = broken_links(doc)
    assert not broken, f"{doc.relative_to(ROOT)}: " + "; ".join(broken)
