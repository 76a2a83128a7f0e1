"""The repository's citations point into its own documents, and every cited section exists."""

import re
import subprocess
from pathlib import Path

ROOT = Path(__file__).parents[1]
EXTERNAL = "reference" + "-facts"  # the authors' notes that were never part of this repository


def _tracked_text_files() -> list[Path]:
    names = subprocess.run(["git", "ls-files"], cwd=ROOT, capture_output=True, text=True, check=True).stdout.split()
    suffixes = {".py", ".md", ".json", ".toml", ".txt", ".yml", ".cfg"}
    # a file deleted but not yet committed is skipped
    return [ROOT / n for n in names if Path(n).suffix in suffixes and (ROOT / n).is_file()]


def test_no_citation_of_a_document_outside_the_repository():
    offenders = [str(p.relative_to(ROOT)) for p in _tracked_text_files() if EXTERNAL in p.read_text()]
    assert offenders == []


def test_every_cited_model_section_exists():
    headings = set(re.findall(r"^#{2,3} (\d+(?:\.\d+)?)[ .]", (ROOT / "docs/model.md").read_text(), re.M))
    table_rows = set(re.findall(r"^\| (8\.\d+) ", (ROOT / "docs/model.md").read_text(), re.M))
    cited = set()
    for path in _tracked_text_files():
        for group in re.findall(r"docs/model\.md\s+§§?([\d.,\s\-and]+)", path.read_text()):
            cited.update(re.findall(r"\d+(?:\.\d+)?", group))
    assert cited, "no citation found"
    missing = sorted(cited - headings - table_rows)
    assert missing == [], f"cited sections missing from docs/model.md: {missing}"


def test_the_readme_command_table_lists_exactly_each_commands_flags():
    """README.md's command table gives each command's usage: the same flags as its argparse parser."""
    import argparse

    from viscobal.cli import build_parser

    subparsers = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    rows = [line for line in (ROOT / "README.md").read_text().splitlines() if line.startswith("| `viscobal ")]
    documented = {}
    for row in rows:
        usage = row.split("` | ")[0]
        documented[re.match(r"\| `viscobal (\w+)", usage).group(1)] = set(re.findall(r"--[a-z][a-z-]*", usage))
    assert set(documented) == set(subparsers.choices)
    for command, parser in subparsers.choices.items():
        flags = {s for a in parser._actions for s in a.option_strings if s.startswith("--") and s != "--help"}
        assert documented[command] == flags, (command, sorted(documented[command] ^ flags))


def test_every_relative_link_and_image_in_the_documents_resolves():
    """A moved figure or renamed document breaks a Markdown link; the repository's own links all resolve."""
    broken = []
    for path in _tracked_text_files():
        if path.suffix != ".md":
            continue
        for target in re.findall(r"\]\(([^)#\s]+)(?:#[^)]*)?\)", path.read_text()):
            if not target.startswith(("http://", "https://")) and not (path.parent / target).exists():
                broken.append(f"{path.relative_to(ROOT)}: {target}")
    assert broken == []
