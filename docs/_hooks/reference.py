"""mkdocs hook: the API reference pages, generated from each package's ``__all__``, and the notebooks.

Each public name (``__all__`` of ``flexarm``, ``flexarm_env``, ``baselines``, ``agents``) is resolved statically
(griffe, nothing imported beyond the packages' light top levels) to the module that defines it, and rendered once
by mkdocstrings, on the page of the first package that exports it from its home package; the other pages list it
with a link. A new name in ``__all__`` appears without editing a page, and one that cannot be resolved fails the
build. ``tests/test_docs.py`` imports this module to check the built site against the same lists.

The notebooks in ``notebooks/`` are added as pages (rendered by mkdocs-jupyter from their stored outputs, not run),
and the repository's ``CHANGELOG.md`` as the changelog page.
"""

from __future__ import annotations

import importlib
from functools import cache
from pathlib import Path

import griffe
from mkdocs.plugins import event_priority
from mkdocs.structure.files import File, Files

ROOT = Path(__file__).resolve().parents[2]
PACKAGES = ("flexarm", "flexarm_env", "baselines", "agents")
TITLES = {
    "flexarm": "the distribution's own name: the main entry points",
    "flexarm_env": "the model and the environments",
    "baselines": "the classical controllers and their evaluation",
    "agents": "residual RL, training and the command line",
}
NOTEBOOK_DIR = "notebooks"


def public_names(package: str) -> list[str]:
    """``package.__all__`` as the running interpreter sees it (the packages' top levels are cheap to import)."""
    return list(importlib.import_module(package).__all__)


@cache
def _modules() -> dict[str, griffe.Module]:
    loader = griffe.GriffeLoader(search_paths=[str(ROOT)])
    mods = {name: loader.load(name) for name in PACKAGES}
    loader.resolve_aliases(external=False, implicit=False)
    return mods


def _walk(module: griffe.Module):
    yield module
    for sub in module.modules.values():
        yield from _walk(sub)


@cache
def _index() -> dict[str, list[str]]:
    """Name -> every dotted path of the four packages that defines it itself (not by an import), built once."""
    index: dict[str, list[str]] = {}
    for top in _modules().values():
        for mod in _walk(top):
            for name, member in mod.members.items():
                if not member.is_alias:
                    index.setdefault(name, []).append(f"{mod.path}.{name}")
    return index


def _definitions(name: str) -> list[str]:
    """Every module of the four packages that defines ``name`` itself (not by an import)."""
    return list(_index().get(name, []))


@cache
def canonical_path(package: str, name: str) -> str:
    """The dotted path of the object that ``package.name`` is, in the module that defines it."""
    member = _modules()[package].members.get(name)
    if member is not None:
        if not member.is_alias:
            return member.path
        try:
            return member.final_target.path
        except (griffe.AliasResolutionError, griffe.CyclicAliasError):
            pass
    # a name exported lazily (PEP 562 __getattr__): the one module of the packages that defines it
    found = _definitions(name)
    if len(found) != 1:
        raise LookupError(f"cannot resolve {package}.{name}: defined in {found or 'no module'}")
    return found[0]


def render_page(path: str) -> str:
    """The package whose reference page renders the object at ``path``: its home package if that exports it,
    else the first package of :data:`PACKAGES` that does."""
    home = path.split(".")[0]
    exporters = [p for p in PACKAGES if any(canonical_path(p, n) == path for n in public_names(p))]
    return home if home in exporters else exporters[0]


def page_uri(package: str) -> str:
    return f"reference/{package}.md"


def reference_page(package: str) -> str:
    names = public_names(package)
    lines = [
        f"# `{package}`: {TITLES[package]}",
        "",
        f"::: {package}",
        "    options:",
        "      members: false",
        "      show_root_heading: false",
        "      show_root_toc_entry: false",
        "",
        f"## Public names (`{package}.__all__`)",
        "",
        "| name | defined in |",
        "|---|---|",
    ]
    rendered = []
    for name in names:
        path = canonical_path(package, name)
        module = path.rsplit(".", 1)[0]
        lines.append(f"| [`{package}.{name}`][{path}] | `{module}` |")
        if render_page(path) == package and path not in rendered:
            rendered.append(path)
    lines.append("")
    for path in rendered:
        lines += [f"::: {path}", ""]
    return "\n".join(lines)


def reference_index() -> str:
    lines = [
        "# API reference",
        "",
        "Generated from the `__all__` of each package: every public name is documented once, on the page of the",
        "package that defines it, and listed on the page of every package that exports it.",
        "",
        "| package | what it holds |",
        "|---|---|",
    ]
    lines += [f"| [`{p}`]({p}.md) | {TITLES[p]} |" for p in PACKAGES]
    return "\n".join(lines) + "\n"


def notebooks() -> list[Path]:
    return sorted((ROOT / NOTEBOOK_DIR).glob("*.ipynb"))


@event_priority(50)  # before mkdocs-jupyter's on_files turns the notebooks into pages
def on_files(files: Files, config) -> Files:
    files.append(File.generated(config, "reference/index.md", content=reference_index()))
    for package in PACKAGES:
        files.append(File.generated(config, page_uri(package), content=reference_page(package)))
    changelog = (ROOT / "CHANGELOG.md").read_text(encoding="utf-8")
    files.append(File.generated(config, "changelog.md", content=changelog))
    for nb in notebooks():
        # a plain File with the repository as its source folder (mkdocs-jupyter's wrapper reads abs_src_path)
        files.append(File(f"{NOTEBOOK_DIR}/{nb.name}", str(ROOT), config.site_dir, config.use_directory_urls))
    return files
