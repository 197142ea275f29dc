"""The documentation keeps up with the tree: every relative link in README.md and docs/*.md reaches an existing
file (and, for a link into a Markdown file, an existing heading), every module path and dotted name of the package
they mention exists, and the README's command table names the real commands."""

from __future__ import annotations

import importlib
import re
from pathlib import Path

import pytest
from conftest import ROOT

from lmsim_zenoh.runtime.registry import commands, nodes_package

DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
LINK = re.compile(r"!?\[(?:[^\]\[]|\[[^\]]*\])*\]\(\s*<?([^)\s>]+)>?(?:\s+\"[^\"]*\")?\s*\)")


def prose(text: str) -> list[str]:
    """The lines outside fenced code blocks, inline code spans blanked out."""
    out, fence = [], None
    for line in text.splitlines():
        m = re.match(r"^\s*(```+|~~~+)", line)
        if m:
            mark = m.group(1)[0] * 3
            if fence is None:
                fence = mark
            elif mark == fence:
                fence = None
            continue
        if fence is None:
            out.append(re.sub(r"(`+)(?:(?!\1).)+?\1", lambda s: " " * len(s.group(0)), line))
    return out


def anchors(path: Path) -> set[str]:
    """GitHub's anchors of a Markdown file's headings: lower case, punctuation dropped, spaces as '-',
    repeats numbered."""
    seen: dict[str, int] = {}
    out = set()
    fence = False
    for line in path.read_text().splitlines():
        if re.match(r"^\s*(```|~~~)", line):
            fence = not fence
            continue
        m = None if fence else re.match(r"^#{1,6}\s+(.*?)\s*#*\s*$", line)
        if m:
            text = re.sub(r"\[([^\]]*)\]\([^)]*\)", r"\1", m.group(1))  # a link in a heading shows its text
            slug = re.sub(r"[^\w\- ]", "", text.lower()).replace(" ", "-")
            n = seen.get(slug, 0)
            seen[slug] = n + 1
            out.add(slug if n == 0 else f"{slug}-{n}")
    return out


def links(path: Path) -> list[str]:
    return [m.group(1) for line in prose(path.read_text()) for m in LINK.finditer(line)]


def test_the_link_finder_sees_links():
    assert "docs/nodes.md" in links(ROOT / "README.md")
    assert prose("a\n```\n[x](nowhere.md)\n```\n`[y](nowhere.md)` b") == ["a", " " * len("`[y](nowhere.md)`") + " b"]


@pytest.mark.parametrize("doc", DOCS, ids=lambda p: str(p.relative_to(ROOT)))
def test_relative_links_reach_existing_files(doc):
    broken = []
    for target in links(doc):
        if re.match(r"^[a-z][a-z0-9+.-]*:", target):  # https:, mailto: ...: not ours to check
            continue
        file, _, anchor = target.partition("#")
        dest = (doc.parent / file).resolve() if file else doc
        if not dest.exists():
            broken.append(f"{target}: no {dest.relative_to(ROOT) if dest.is_relative_to(ROOT) else dest}")
        elif anchor and dest.suffix == ".md" and anchor not in anchors(dest):
            broken.append(f"{target}: no heading #{anchor} in {dest.name}")
    assert not broken, f"{doc.relative_to(ROOT)}: " + "; ".join(broken)


# Module paths (``lmsim_zenoh/filters/base.py``, ``nodes/filter.py``, ``tests/filter_sim.py``) and dotted names of the
# package (``lmsim_zenoh.core.motion.is_stop``), anywhere in a doc, code blocks included; and the names a code block
# imports from the package (``from lmsim_zenoh.filters import Estimate, Filter``).
PY_PATH = re.compile(r"(?<![\w/.-])((?:lmsim_zenoh|nodes|tests|benchmarks|docs/examples)/(?:\w+/)*\w+\.py)(?![\w/])")
DOTTED = re.compile(r"(?<![\w./-])(lmsim_zenoh(?:\.\w+)+)")
FROM_IMPORT = re.compile(r"^\s*from\s+(lmsim_zenoh(?:\.\w+)*)\s+import\s+([\w ,]+)", re.M)
# What a doc shows being created (docs/filters.md's example filter), not a module of the tree: these and the names
# in them are not looked for.
SHOWN_NEW = {"lmsim_zenoh/filters/map_average.py", "lmsim_zenoh.filters.map_average"}


def module_names(text: str) -> list[str]:
    """The module paths and dotted names of the package that ``text`` mentions, each import's names as
    ``module.name``."""
    found = [m.group(1) for m in PY_PATH.finditer(text)] + [m.group(1) for m in DOTTED.finditer(text)]
    for m in FROM_IMPORT.finditer(text):
        found += [f"{m.group(1)}.{n.split(' as ')[0].strip()}" for n in m.group(2).split(",") if n.strip()]
    return found


def resolves(dotted: str) -> bool:
    """Whether ``dotted`` is a module of the package, or an attribute of one (a class, a function, a constant)."""
    nodes_package()  # lmsim_zenoh.nodes, in a checkout too
    parts = dotted.split(".")
    for i in range(len(parts), 0, -1):
        try:
            obj = importlib.import_module(".".join(parts[:i]))
        except ModuleNotFoundError as e:
            if e.name is not None and ".".join(parts[:i]).startswith(e.name):
                continue  # no such module: try the name as an attribute of its parent
            raise
        for a in parts[i:]:
            if not hasattr(obj, a):
                return False
            obj = getattr(obj, a)
        return True
    return False


def test_the_module_finder_sees_modules():
    text = ("see `lmsim_zenoh/core/motion.py`, nodes/filter.py and lmsim_zenoh.core.motion.is_stop.\n"
            "```python\nfrom lmsim_zenoh.filters import Estimate, Filter as F  # comment\n```\n"
            "not these: `lmsim_zenoh/filters/<kind>.py`, nodes/<module>.py, my_pkg/nodes/x.py")
    assert module_names(text) == ["lmsim_zenoh/core/motion.py", "nodes/filter.py", "lmsim_zenoh.core.motion.is_stop",
                                  "lmsim_zenoh.filters", "lmsim_zenoh.filters.Estimate", "lmsim_zenoh.filters.Filter"]
    assert resolves("lmsim_zenoh.core.motion.is_stop") and resolves("lmsim_zenoh.nodes.filter.FilterOptions")
    assert not resolves("lmsim_zenoh.core.motion.no_such_thing") and not resolves("lmsim_zenoh.no_such_module")


@pytest.mark.parametrize("doc", DOCS, ids=lambda p: str(p.relative_to(ROOT)))
def test_named_modules_exist(doc):
    missing = []
    for name in dict.fromkeys(module_names(doc.read_text())):
        if any(name == new or name.startswith(new + ".") for new in SHOWN_NEW):
            continue
        if name.endswith(".py"):
            if not (ROOT / name).is_file():
                missing.append(name)
        elif not resolves(name):
            missing.append(name)
    assert not missing, f"{doc.relative_to(ROOT)} names what does not exist: {', '.join(missing)}"


def command_table() -> list[str]:
    """The commands in the first column of the README's command table: the table under '## Commands' whose
    header's first cell is 'command'."""
    text = (ROOT / "README.md").read_text()
    section = re.search(r"^## Commands\s*$(.*?)(?=^## |\Z)", text, flags=re.M | re.S)
    assert section, "README.md has no '## Commands' section"
    lines = section.group(1).splitlines()
    start = next((i for i, line in enumerate(lines) if re.match(r"^\|\s*command\s*\|", line)), None)
    assert start is not None, "no table with a 'command' column under '## Commands'"
    rows = []
    for line in lines[start + 2:]:  # past the header and its |---| line
        if not line.startswith("|"):
            break
        m = re.match(r"^\|\s*`lmsim ([a-z_]+)", line)
        assert m, f"a row of the command table that names no `lmsim <command>`: {line}"
        rows.append(m.group(1))
    return rows


def test_the_readme_command_table_names_real_commands():
    named = command_table()
    assert named, "no `lmsim <command>` rows in the README's command table"
    real = commands()
    assert [c for c in named if c not in real] == [], f"not commands: {sorted(set(named) - set(real))}"
    assert len(named) == len(set(named)), "a command has two rows"
    # and every built-in command has its row (a plug-in's command is its own package's to document)
    assert sorted(set(nodes_package().COMMANDS) - set(named)) == []
