"""Every relative link in README.md, CHANGELOG.md and docs/ resolves: the file exists and, for `page.md#anchor`,
the page has a heading with that anchor (GitHub's: lower case, punctuation dropped, spaces to hyphens).
README's commands: its test command is the one .ci/run runs, and its main job is built, not written out."""

import os
import re
import shlex
import unicodedata
from glob import glob

import pytest

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PAGES = sorted(
    [os.path.join(REPO, "README.md"), os.path.join(REPO, "CHANGELOG.md")]
    + glob(os.path.join(REPO, "docs", "*.md"))
    + glob(os.path.join(REPO, "docs", "results", "*.md"))
)
LINK = re.compile(r"!?\[[^\]]*\]\(([^)\s]+)\)")
FENCE = re.compile(r"^(```|~~~)")


def prose_lines(text: str) -> list[str]:
    """The lines outside fenced code blocks (a link-like string in a command is not a link)."""
    lines, fenced = [], False
    for line in text.splitlines():
        if FENCE.match(line.strip()):
            fenced = not fenced
        elif not fenced:
            lines.append(line)
    return lines


def slug(heading: str) -> str:
    """GitHub's anchor of a heading: lower case, only letters, digits, spaces, hyphens and underscores kept, each
    space a hyphen."""
    text = heading.strip().lower()
    kept = "".join(c for c in text if c in " -_" or unicodedata.category(c)[0] in "LN")
    return kept.replace(" ", "-")


def anchors(path: str) -> set[str]:
    """Every heading anchor of a markdown file, a repeated heading's as GitHub numbers them (-1, -2, ...)."""
    seen: dict[str, int] = {}
    out = set()
    with open(path, encoding="utf-8") as f:
        for line in prose_lines(f.read()):
            m = re.match(r"^#{1,6}\s+(.*?)\s*#*\s*$", line)
            if m:
                base = slug(m.group(1))
                n = seen.get(base, 0)
                seen[base] = n + 1
                out.add(base if n == 0 else f"{base}-{n}")
    return out


def broken_links(page: str) -> list[str]:
    """One line per relative link of ``page`` whose file or anchor does not exist."""
    with open(page, encoding="utf-8") as f:
        lines = prose_lines(f.read())
    problems = []
    for line in lines:
        for target in LINK.findall(line):
            if re.match(r"^[a-z][a-z0-9+.-]*:", target):  # https:, mailto:: not checked offline
                continue
            path, _, anchor = target.partition("#")
            full = os.path.normpath(os.path.join(os.path.dirname(page), path)) if path else page
            if not os.path.exists(full):
                problems.append(f"{target}: no such file {os.path.relpath(full, REPO)}")
            elif anchor and full.endswith(".md") and anchor not in anchors(full):
                problems.append(f"{target}: {os.path.relpath(full, REPO)} has no heading #{anchor}")
    return problems


@pytest.mark.parametrize("page", PAGES, ids=lambda p: os.path.relpath(p, REPO))
def test_every_relative_link_resolves(page):
    assert broken_links(page) == []


def test_the_checker_finds_a_missing_file_and_a_missing_anchor(tmp_path):
    (tmp_path / "other.md").write_text("# Other page\n\n## README's main job: why\n\n## Twice\n\n## Twice\n")
    (tmp_path / "page.md").write_text(
        "[ok](other.md#readmes-main-job-why) [ok2](other.md#twice-1) [self](#top)\n\n# Top\n"
        "[gone](missing.md) [bad anchor](other.md#no-such-heading)\n"
        "```\n[in code](not-checked.md)\n```\n"
    )
    assert broken_links(str(tmp_path / "page.md")) == [
        "missing.md: no such file " + os.path.relpath(str(tmp_path / "missing.md"), REPO),
        "other.md#no-such-heading: " + os.path.relpath(str(tmp_path / "other.md"), REPO) + " has no heading "
        "#no-such-heading",
    ]


def fenced_commands(text: str) -> list[str]:
    """The lines inside README's bash blocks."""
    out, fenced = [], False
    for line in text.splitlines():
        if FENCE.match(line.strip()):
            fenced = not fenced
        elif fenced:
            out.append(line.strip())
    return out


def test_readmes_test_command_is_the_one_ci_runs():
    with open(os.path.join(REPO, "README.md"), encoding="utf-8") as f:
        readme = fenced_commands(f.read())
    test_line = next(c for c in readme if "pytest" in c)
    steps = [shlex.split(step) for step in test_line.split("&&")]
    with open(os.path.join(REPO, ".ci", "run"), encoding="utf-8") as f:
        ci = [shlex.split(line.split("#")[0]) for line in f if line.split("#")[0].strip()]
    pytest_steps = [s for s in steps if "pytest" in s]
    assert pytest_steps and all(s in ci for s in pytest_steps)  # the very pytest command, same options
    install = next(s for s in steps if s[:2] == ["pip", "install"])
    assert any(c[:2] == ["pip", "install"] and c[-2:] == install[-2:] for c in ci)  # the same requirements file
    assert ["python3", "-m", "venv", ".venv"] in steps and ["python3", "-m", "venv", ".venv"] in ci


def test_readme_runs_the_main_job_from_its_one_source_and_stays_short():
    with open(os.path.join(REPO, "README.md"), encoding="utf-8") as f:
        text = f.read()
    first = fenced_commands(text)[0]
    assert first.endswith("python -m repro main-job") and "pip install -r requirements.txt" in first
    assert "--pretrain-flags=" not in text  # the cpu command is built by repro/registry.py, not copied here
    assert len(text.splitlines()) <= 120
