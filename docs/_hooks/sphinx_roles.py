"""griffe extensions for the API reference: the docstrings' reStructuredText markup shown as Markdown, and a class
that takes its module's docstring (``__doc__ = __doc__``, as ``FlexLinkEnv`` does) given that docstring.

The docstrings use Sphinx roles (``:class:`x```, ``:func:`~a.b```), ``::`` literal-block markers and doctest
blocks (``>>>`` lines and their output), which Markdown would show raw or as nested quotes. A role becomes inline
code of its target (``~`` keeps the last component), a paragraph ending in ``::`` ends in ``:`` (the indented
block after it is a code block in Markdown too) and a doctest block becomes a fenced ``pycon`` code block.
"""

from __future__ import annotations

import re
from typing import Any

import griffe

ROLE = re.compile(r":(?:py:)?(?:class|func|meth|mod|data|attr|obj|exc|const|ref|term):`(~?)([^`<]+?)(?:\s*<([^>]+)>)?`")
LITERAL_MARKER = re.compile(r"(\S)::[ \t]*$", re.MULTILINE)


def _role(match: re.Match) -> str:
    tilde, text, target = match.groups()
    shown = (target or text).strip() if not target else text.strip()
    if tilde:
        shown = shown.rsplit(".", 1)[-1]
    return f"`{shown}`"


def fence_doctests(text: str) -> str:
    """Each doctest block of ``text`` (from a ``>>>`` line to the next blank line) inside a ``pycon`` fence; a block
    already in a fence is left alone, so the rewrite is idempotent."""
    out: list[str] = []
    lines = text.split("\n")
    fenced, i = False, 0
    while i < len(lines):
        line = lines[i]
        stripped = line.lstrip()
        if stripped.startswith("```"):
            fenced = not fenced
        elif not fenced and stripped.startswith(">>>"):
            indent = line[: len(line) - len(stripped)]
            block = []
            while i < len(lines) and lines[i].strip():
                block.append(lines[i])
                i += 1
            out += [f"{indent}```pycon", *block, f"{indent}```"]
            continue
        out.append(line)
        i += 1
    return "\n".join(out)


def markdown(text: str) -> str:
    """``text`` with its Sphinx roles, ``::`` markers and doctest blocks rewritten for Markdown."""
    return fence_doctests(LITERAL_MARKER.sub(r"\1:", ROLE.sub(_role, text)))


class SphinxRoles(griffe.Extension):
    """Rewrites every docstring once it is read (modules and packages included) and again after loading (the
    rewrite is idempotent)."""

    def on_instance(self, *, obj: griffe.Object, **kwargs: Any) -> None:  # noqa: ARG002
        if obj.docstring is not None:
            obj.docstring.value = markdown(obj.docstring.value)

    on_object = on_instance


class ModuleDocstringClasses(griffe.Extension):
    """A class body's ``__doc__ = __doc__`` makes the module docstring the class's (static analysis misses it)."""

    def on_class_members(self, *, cls: griffe.Class, **kwargs: Any) -> None:  # noqa: ARG002
        attr = cls.members.get("__doc__")
        if cls.docstring is None and attr is not None and str(getattr(attr, "value", "")) == "__doc__":
            module = cls.module
            if module.docstring is not None:
                cls.docstring = griffe.Docstring(markdown(module.docstring.value), parent=cls)
