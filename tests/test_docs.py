"""The repository stands alone: every reason the code cites, every page a text names and every
link a page holds resolves to a file here (or to a public source named in full)."""

from __future__ import annotations

import ast
import io
import re
import tokenize
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
# Notes of the people who wrote the brief, not in this repository: never to be cited.
OUTSIDE = ("DESIGN.md", "ERRATA.md", "ISOA.md", "shared/", "paper/")


def sections():
    out = {}
    for page in DOCS.glob("*.md"):
        for name in re.findall(r"^#+ \[([a-z0-9-]+)\]", page.read_text(), re.M):
            out.setdefault(name, []).append(page.name)
    return out


def prose(path: Path):
    """The comments and docstrings of a source file: where its citations are."""
    src = path.read_text()
    for tok in tokenize.generate_tokens(io.StringIO(src).readline):
        if tok.type == tokenize.COMMENT:
            yield tok.string
    for node in ast.walk(ast.parse(src)):
        if isinstance(node, (ast.Module, ast.FunctionDef, ast.ClassDef)):
            doc = ast.get_docstring(node)
            if doc:
                yield doc


def citations(text):
    """`[name]` citations: a lower-case word of three letters or more in brackets, not a
    skew-symmetric matrix (`[omega]x`) and not the convention's own placeholder."""
    for m in re.finditer(r"\[([a-z][a-z0-9-]{2,})\](?!x)(?!\()", text):
        if m.group(1) != "name":
            yield m.group(1)


def sources():
    return [p for d in ("drake_gnc", "bench", "diagrams", "maps") for p in (ROOT / d).rglob("*.py")]


def test_every_cited_reason_is_a_section_of_docs():
    known = sections()
    missing = sorted(
        f"{p.relative_to(ROOT)}: [{name}]"
        for p in sources()
        for text in prose(p)
        for name in citations(text)
        if name not in known
    )
    assert not missing, "citations with no section in docs/:\n" + "\n".join(missing)


def test_no_section_name_is_used_twice():
    twice = {k: v for k, v in sections().items() if len(v) > 1}
    assert not twice


def test_every_page_named_exists():
    texts = [(p, p.read_text()) for p in [*sources(), *DOCS.glob("*.md"), ROOT / "README.md"]]
    bad = []
    for p, text in texts:
        for name in re.findall(r"docs/([A-Za-z0-9_-]+\.md)", text):
            if not (DOCS / name).is_file():
                bad.append(f"{p.relative_to(ROOT)}: docs/{name}")
        if p.suffix == ".md":
            for target in re.findall(r"\]\(([^)#:\s]+)(?:#[^)]*)?\)", text):
                if not (p.parent / target).exists():
                    bad.append(f"{p.relative_to(ROOT)}: link {target}")
    assert not bad, "\n".join(bad)


def test_nothing_cites_notes_outside_the_repository():
    texts = [*sources(), *DOCS.glob("*.md"), ROOT / "README.md", *(ROOT / "tests").glob("*.py")]
    bad = [
        f"{p.relative_to(ROOT)}: {word}"
        for p in texts
        if p.name != Path(__file__).name
        for word in OUTSIDE
        if word in p.read_text()
    ]
    assert not bad, "\n".join(bad)


def test_the_citation_check_finds_a_missing_section():
    """The checks above are worth their failure: a made-up citation is caught, the notation
    they leave alone is not."""
    text = "see [no-such-reason], the skew [omega]x, [k] an index, the [name] convention"
    assert list(citations(text)) == ["no-such-reason"]
    assert "no-such-reason" not in sections()
