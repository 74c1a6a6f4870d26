"""A Griffe extension that lets mkdocstrings render this project's plain docstrings.

The docstrings of ``envs`` and ``moec_jax`` are written for people reading the source: Sphinx roles
(``:mod:`x```), reST literal blocks (``Quick start::``), field lines (``index: int32[B] k* ...``) and
``Args:`` blocks that are sometimes Google style and sometimes one line of prose.  This extension
rewrites each docstring's *text* (never the source files) before it is parsed, so that:

* Sphinx roles become inline code;
* a line ending in ``::`` before an indented block ends in ``:`` (the block stays a code block);
* runs of two or more field lines (``name: description``) become a bullet list;
* an ``Args:`` / ``Returns:`` / ``Raises:`` header with text on its own line (``Args: keys [B, 2]; ...``),
  and a Google section whose items are not all ``name: description``, become a bold label with one
  line per item instead of a section that the Google parser would drop lines of;
* a line that starts with ``#`` (a comment) stays text instead of becoming a heading;
* well-formed Google sections are left as they are and render as parameter tables.

It is loaded by ``mkdocs.yml`` (``plugins.mkdocstrings.handlers.python.options.extensions``); the
directory is excluded from the site with ``exclude_docs``.
"""
from __future__ import annotations

import re

import griffe

_ROLE = re.compile(r":(?:mod|class|func|meth|data|attr|obj|exc):`~?([^`]+)`")
_SECTION = re.compile(
    r"^(?P<indent>\s*)(?P<name>Args|Arguments|Params|Parameters|Returns|Return|Raises|Yields|Attributes"
    r"|Keyword Args|Keyword Arguments|Other Parameters|Examples|Warns|Warnings):(?P<rest>.*)$")
_PARAM_SECTIONS = {"args", "arguments", "params", "parameters", "keyword args", "keyword arguments",
                   "other parameters", "attributes"}
_ITEM = re.compile(r"^\*{0,2}[A-Za-z_][\w.]*(\s*\([^)]*\))?:(\s|$)")
_FIELD = re.compile(r"^(?P<indent>\s{0,3})(?P<name>[A-Za-z_][\w.]*(?:\[[^\]]*\])?):\s+(?P<desc>\S.*)$")


def _indent(line: str) -> int:
    return len(line) - len(line.lstrip(" "))


def _section_body(lines: list[str], start: int, indent: int) -> int:
    """Index one past the last line of the section body that starts at ``start``."""
    end = start
    while end < len(lines):
        line = lines[end]
        if line.strip() and _indent(line) <= indent:
            break
        if not line.strip():
            # a blank line ends the section unless an indented line follows
            nxt = end + 1
            if nxt >= len(lines) or not lines[nxt].strip() or _indent(lines[nxt]) <= indent:
                break
        end += 1
    return end


def _as_lines(label: str, rest: str, body: list[str], indent: str) -> list[str]:
    """A bold label and the body's items, one bullet each (wrapped lines joined to their item)."""
    items: list[str] = []
    if rest.strip():
        items.append(rest.strip())
    for b in body:
        if not b.strip():
            continue
        # a new item where a ``name:`` starts or the previous one ended a sentence; else a wrapped line
        if not items or _ITEM.match(b.strip()) or items[-1].endswith((".", ";")):
            items.append(b.strip())
        else:
            items[-1] += " " + b.strip()
    out = ["", f"{indent}**{label}:**", ""]
    out += [f"{indent}- {item}" for item in items]
    out.append("")
    return out


def _split_items(body: list[str], names: set[str]) -> list[str]:
    """``slot: int32[]; z: float32[D]`` -> one line per parameter, where the names are parameters."""
    if not names:
        return body
    alt = "|".join(sorted((re.escape(n) for n in names), key=len, reverse=True))
    split = re.compile(rf"(?<=[;.])\s+(?=(?:{alt}):\s)")
    out = []
    for b in body:
        pad = " " * _indent(b)
        out += [pad + part.strip() for part in split.split(b)] if b.strip() else [b]
    return out


def _fix_sections(lines: list[str], names: set[str] = frozenset()) -> list[str]:
    out: list[str] = []
    i = 0
    in_fence = False
    while i < len(lines):
        line = lines[i]
        if line.lstrip().startswith("```"):
            in_fence = not in_fence
        m = None if in_fence else _SECTION.match(line)
        if not m:
            out.append(line)
            i += 1
            continue
        indent = len(m["indent"])
        if m["rest"].strip():
            # "Args: text" is a paragraph: it runs to the next blank line or section, whatever the indentation
            end = i + 1
            while end < len(lines) and lines[end].strip() and not _SECTION.match(lines[end]):
                end += 1
        else:
            end = _section_body(lines, i + 1, indent)
        body = lines[i + 1:end]
        name = m["name"]
        well_formed = bool(not m["rest"].strip() and any(b.strip() for b in body))
        if well_formed and name.lower() in _PARAM_SECTIONS:
            base = min(_indent(b) for b in body if b.strip())
            body = [x for b in body for x in ([b] if _indent(b) > base else _split_items([b], names))]
            base = min(_indent(b) for b in body if b.strip())
            tops = [b.strip() for b in body if b.strip() and _indent(b) == base]
            well_formed = all(_ITEM.match(t) for t in tops)
        if well_formed:
            # Google sections need a blank line above them.
            if out and out[-1].strip():
                out.append("")
            out.append(line)
            out += body
        else:
            out += _as_lines(name, m["rest"], body, m["indent"])
        i = end
    return out


def _fix_fields(lines: list[str]) -> list[str]:
    """A paragraph that starts with a field line and holds two or more (``name: description`` at one
    indentation) becomes a bullet list, its other lines joined to the item above them.  Code blocks, fences,
    Google sections and lists are left alone."""
    out: list[str] = []
    i = 0
    in_fence = False
    prev_blank = True
    while i < len(lines):
        line = lines[i]
        stripped = line.strip()
        if stripped.startswith("```") or in_fence:
            if stripped.startswith("```"):
                in_fence = not in_fence
            out.append(line)
            i += 1
            prev_blank = False
            continue
        if not stripped:
            out.append(line)
            i += 1
            prev_blank = True
            continue
        # a paragraph: this line and the non-blank lines after it (up to a fence)
        j = i
        while j < len(lines) and lines[j].strip() and not lines[j].strip().startswith("```"):
            j += 1
        para = lines[i:j]
        first = para[0]
        code = prev_blank and _indent(first) >= 4
        section = bool(_SECTION.match(first)) or first.lstrip().startswith(("- ", "* ", "**"))
        fm = _FIELD.match(first)
        base = _indent(first)
        fields = [ln for ln in para if _FIELD.match(ln) and _indent(ln) == base]
        if code or section or not fm or len(fields) < 2:
            out += para
        else:
            items: list[str] = []
            for ln in para:
                m = _FIELD.match(ln)
                if m and _indent(ln) == base:
                    items.append(f"- `{m['name']}`: {m['desc'].strip()}")
                else:
                    items[-1] += " " + ln.strip()
            if out and out[-1].strip():
                out.append("")
            out += items
        i = j
        prev_blank = False
    return out


def rewrite(text: str, names: set[str] = frozenset()) -> str:
    """The docstring ``text`` as Markdown that the Google parser and Python-Markdown read as meant."""
    text = _ROLE.sub(r"`\1`", text)
    lines = text.split("\n")
    # reST literal blocks: "Quick start::" -> "Quick start:" (the indented block after it stays code)
    lines = [re.sub(r"::\s*$", ":", ln) if ln.rstrip().endswith("::") else ln for ln in lines]
    lines = _fix_sections(lines, set(names))
    lines = _fix_fields(lines)
    # a line that starts with "#" is a comment in the source, not a Markdown heading
    lines = [re.sub(r"^(\s{0,3})#", r"\1\\#", ln) for ln in lines]
    return "\n".join(lines).strip("\n")


class PlainDocstrings(griffe.Extension):
    """Rewrite every docstring's text with :func:`rewrite` when Griffe loads an object."""

    def on_instance(self, *, node, obj, agent, **kwargs) -> None:  # noqa: D102
        if obj.docstring is not None:
            names = {p.name.lstrip("*") for p in getattr(obj, "parameters", None) or ()}
            obj.docstring.value = rewrite(obj.docstring.value, names)
