"""griffe extensions for the API reference: the docstrings' reStructuredText markup shown as Markdown, and a class
that takes its module's docstring (``__doc__ = __doc__``, as ``FlexLinkEnv`` does) given that docstring.

The docstrings use Sphinx roles (``:class:`x```, ``:func:`~a.b```) and ``::`` literal-block markers, which
Markdown would show raw. A role becomes inline code of its target (``~`` keeps the last component), and a
paragraph ending in ``::`` ends in ``:`` (the indented block after it is a code block in Markdown too).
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


def markdown(text: str) -> str:
    """``text`` with its Sphinx roles and ``::`` markers rewritten for Markdown."""
    return LITERAL_MARKER.sub(r"\1:", ROLE.sub(_role, text))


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
