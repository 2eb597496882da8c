"""Griffe extension for the API reference: the reStructuredText bits of the Google-style docstrings, as Markdown.

The docstrings are written for readers of the source and of ``help()``; a few of them use Sphinx markup:

- ``.. math::`` blocks (the expression on the same line, or an indented block below) become ``$$ ... $$`` blocks
  for ``pymdownx.arithmatex`` (rendered by MathJax);
- ``:math:`x``` becomes ``$x$``;
- an ``Example:`` section becomes ``Examples:`` (the Google-style name griffe renders as a console session);
- an Args entry that documents several parameters at once (``rtol, atol: tolerances``) becomes one entry per
  parameter with the shared description, so griffe can still check each name against the signature;
- ``:func:`x```, ``:class:`x```, ``:meth:`x```, ``:mod:`x```, ``:attr:`x```, ``:data:`x```, ``:exc:`x```
  become code spans ``x`` (a leading ``~`` is dropped).

Only the rendered documentation changes; the modules are not touched.
"""

from __future__ import annotations

import re

import griffe

_ROLE = re.compile(r":(?:py:)?(?:func|class|meth|mod|attr|data|exc|obj):`~?([^`]+)`")
_MATH_ROLE = re.compile(r":math:`([^`]+)`")
_EXAMPLE_SECTION = re.compile(r"^(\s*)Example:[ \t]*$", re.MULTILINE)
_ARGS_SECTION = re.compile(
    r"^(\s*)(?:Args|Arguments|Params|Parameters|Keyword Args|Keyword Arguments|Other Parameters):\s*$"
)
_GROUPED_ITEM = re.compile(r"^(\s+)([A-Za-z_]\w*(?:\s*,\s*[A-Za-z_]\w*)+)(\s*\([^)]*\))?:(.*)$")
_MATH_DIRECTIVE = re.compile(r"^(?P<indent>\s*)\.\. math::\s*(?P<rest>.*)$")


def _indent_of(line: str) -> int:
    return len(line) - len(line.lstrip())


def _math_blocks(text: str) -> str:
    lines = text.splitlines()
    out: list[str] = []
    i = 0
    while i < len(lines):
        m = _MATH_DIRECTIVE.match(lines[i])
        if not m:
            out.append(lines[i])
            i += 1
            continue
        indent, base = m["indent"], len(m["indent"])
        body = [m["rest"]] if m["rest"].strip() else []
        i += 1
        while i < len(lines) and (not lines[i].strip() or _indent_of(lines[i]) > base):
            body.append(lines[i].strip())
            i += 1
        # one $$ block per equation (the directive's blank-line-separated paragraphs)
        equations: list[list[str]] = [[]]
        for b in body:
            if b:
                equations[-1].append(b)
            elif equations[-1]:
                equations.append([])
        if out and out[-1].strip():
            out.append("")
        for eq in (e for e in equations if e):
            out += [f"{indent}$$", *(f"{indent}{e}" for e in eq), f"{indent}$$", ""]
    return "\n".join(out)


def _split_grouped_params(text: str) -> str:
    lines = text.splitlines()
    out: list[str] = []
    i = 0
    while i < len(lines):
        header = _ARGS_SECTION.match(lines[i])
        out.append(lines[i])
        i += 1
        if not header:
            continue
        base = len(header[1])
        while i < len(lines) and (not lines[i].strip() or _indent_of(lines[i]) > base):
            item = _GROUPED_ITEM.match(lines[i])
            if not item:
                out.append(lines[i])
                i += 1
                continue
            indent, names, kind, desc = item[1], item[2], item[3] or "", item[4]
            i += 1
            more = []
            while i < len(lines) and lines[i].strip() and _indent_of(lines[i]) > len(indent):
                more.append(lines[i])
                i += 1
            for name in (n.strip() for n in names.split(",")):
                out += [f"{indent}{name}{kind}:{desc}", *more]
    return "\n".join(out)


def rst_to_markdown(text: str) -> str:
    """The docstring ``text`` with its Sphinx math and cross-reference roles written as Markdown."""
    text = _math_blocks(text)
    text = _split_grouped_params(text)
    text = _EXAMPLE_SECTION.sub(r"\1Examples:", text)
    text = _MATH_ROLE.sub(lambda m: f"${m[1]}$", text)
    return _ROLE.sub(lambda m: f"`{m[1]}`", text)


class RSTToMarkdown(griffe.Extension):
    """Rewrites each docstring once, when griffe loads the object."""

    def on_instance(self, *, obj: griffe.Object, **kwargs) -> None:
        if obj.docstring is not None:
            obj.docstring.value = rst_to_markdown(obj.docstring.value)
