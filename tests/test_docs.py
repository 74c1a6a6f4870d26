"""The docs cite only what exists: repository paths in docs/*.md and README.md, and relative links inside docs/.

Pure file reading (no JAX, no mkdocs), so it runs in well under a second. A path is a token of an inline code span
or a link target that starts with one of the repository's top folders and looks like a file (a known extension) or
a folder (a trailing ``/``); tokens of command lines that are neither (``--out DIR``, dotted module names, options)
are not paths. A trailing ``:line``, ``::test`` or ``#anchor`` is stripped; an upper-case placeholder segment
(``seed_S``, ``RUN_DIR``) matches anything (the path must then match at least one file); a token with ``<``, ``*``
or ``{`` (a pattern, not a path) is skipped.
"""
from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
PREFIXES = ("benchmarks/", "moec_jax/", "envs/", "experiments/", "tests/", "docs/")
EXTENSIONS = (".json", ".md", ".png", ".gif", ".jsonl", ".py", ".npz", ".txt", ".yml")

_FENCE = re.compile(r"^\s*(```|~~~)")
# an inline code span: a run of backticks, text without a blank line, the same run again
_CODE = re.compile(r"(?<!`)(`+)(?!`)((?:(?!\n\s*\n).)+?)(?<!`)\1(?!`)", re.S)
_LINK = re.compile(r"\]\(\s*<?([^)\s>]+)>?(?:\s+\"[^\"]*\")?\s*\)")
_PLACEHOLDER = re.compile(r"(?<![A-Za-z0-9])[A-Z][A-Z0-9_]*(?![a-z0-9])")
_STRIP = "()[],;:'\"`."


def markdown_files() -> list[Path]:
    files = sorted(DOCS.rglob("*.md"))
    readme = ROOT / "README.md"
    return files + ([readme] if readme.exists() else [])


def prose(text: str) -> str:
    """The text outside fenced code blocks (fenced lines become blank, so line numbers stay)."""
    out, fenced = [], False
    for line in text.split("\n"):
        if _FENCE.match(line):
            fenced = not fenced
            out.append("")
        else:
            out.append("" if fenced else line)
    return "\n".join(out)


def _as_path(token: str) -> str | None:
    token = token.strip().strip(_STRIP.replace(".", "")).rstrip(".,;:)")
    if not token.startswith(PREFIXES) or any(c in token for c in "<*{ "):
        return None
    token = re.split(r"[:#]", token, maxsplit=1)[0]
    if token.endswith("/") or token.endswith(EXTENSIONS):
        return token
    return None


def cited_paths(text: str) -> list[tuple[int, str]]:
    """(line, path) for every repository path in the inline code spans and link targets of ``text``."""
    body = prose(text)
    found = []
    for m in _CODE.finditer(body):
        line = body.count("\n", 0, m.start()) + 1
        for token in m.group(2).split():
            path = _as_path(token)
            if path:
                found.append((line, path))
    for m in _LINK.finditer(body):
        path = _as_path(m.group(1))
        if path:
            found.append((body.count("\n", 0, m.start()) + 1, path))
    return found


def path_exists(path: str, root: Path = ROOT) -> bool:
    if _PLACEHOLDER.search(path):
        pattern = _PLACEHOLDER.sub("*", path.rstrip("/"))
        return any(root.glob(pattern))
    return (root / path).exists()


def relative_links(text: str) -> list[tuple[int, str]]:
    """(line, target) for every link or image target that is not a URL or an anchor on the same page."""
    body = prose(text)
    out = []
    for m in _LINK.finditer(body):
        target = m.group(1)
        if re.match(r"^[a-z][a-z0-9+.-]*:", target) or target.startswith("#"):
            continue
        out.append((body.count("\n", 0, m.start()) + 1, target))
    return out


def _rel(p: Path) -> str:
    return str(p.relative_to(ROOT))


@pytest.mark.parametrize("md", markdown_files(), ids=_rel)
def test_cited_repository_paths_exist(md: Path):
    missing = [f"{_rel(md)}:{line}: {path}" for line, path in cited_paths(md.read_text())
               if not path_exists(path)]
    assert not missing, "paths cited that do not exist:\n" + "\n".join(missing)


@pytest.mark.parametrize("md", sorted(DOCS.rglob("*.md")), ids=_rel)
def test_relative_links_resolve_inside_docs(md: Path):
    bad = []
    for line, target in relative_links(md.read_text()):
        dest = (md.parent / target.split("#", 1)[0]).resolve()
        if DOCS.resolve() not in dest.parents or not dest.is_file():
            bad.append(f"{_rel(md)}:{line}: {target}")
    assert not bad, "links that do not resolve to a file under docs/:\n" + "\n".join(bad)


def test_the_checks_see_the_paths_the_pages_cite():
    """The detector finds the pooled results the results page cites, and would flag a missing one."""
    paths = {p for _, p in cited_paths((DOCS / "results.md").read_text())}
    assert "benchmarks/results/runs/updates_32_d88559a/pooled_18/results.json" in paths
    assert len(paths) >= 10
    sample = ("see `benchmarks/results/nope.json`, `python -m experiments.run --out benchmarks/results/x` "
              "and [a](docs/missing.md); `benchmarks/results/runs/updates_32_d88559a/seed_S/`, "
              "`tests/test_layers.py::test_x`, `moec_jax.core.routing`\n```bash\nls benchmarks/none.json\n```")
    found = [p for _, p in cited_paths(sample)]
    assert found == ["benchmarks/results/nope.json", "benchmarks/results/runs/updates_32_d88559a/seed_S/",
                     "tests/test_layers.py", "docs/missing.md"]
    assert [path_exists(p) for p in found] == [False, True, True, False]
    assert relative_links("[x](../benchmarks/a.png) [y](https://example.org) [z](#here)") == [(1, "../benchmarks/a.png")]
