"""The documentation: the README's shape and its test command, no development history in the user pages, the
strict mkdocs build with an API reference that covers every public name, and the examples in the docstrings and
pages run as doctests."""

from __future__ import annotations

import doctest
import importlib
import importlib.util
import os
import re
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import pytest
import yaml

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
PAGES = sorted(p for p in (ROOT / "docs").rglob("*.md") if not p.name.startswith("_"))


def _hook():
    """docs/_hooks/reference.py, the generator of the API reference (imported from its file)."""
    spec = importlib.util.spec_from_file_location("flexarm_docs_reference", ROOT / "docs" / "_hooks" / "reference.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


reference = _hook()


# ------------------------------------------------------------------------------------------------ the README
def test_readme_is_short() -> None:
    assert len(README.read_text().splitlines()) <= 250


def _readme_test_command() -> str:
    text = README.read_text()
    blocks = re.findall(r"```bash\n(.*?)```", text, re.S)
    commands = [line for b in blocks for line in b.splitlines() if "-m pytest" in line]
    assert len(commands) == 1, commands
    return commands[0].strip()


def test_ci_runs_the_readme_test_command_exactly() -> None:
    ci = (ROOT / ".ci" / "run").read_text().splitlines()
    assert _readme_test_command() in [line.strip() for line in ci]


def test_readme_test_command_installs_the_docs_extra() -> None:
    """The docs build is a test, so the test command installs what it needs."""
    assert "docs" in re.search(r'-e "\.\[([^\]]+)\]"', _readme_test_command()).group(1).split(",")


# Phrases that tell the development history: earlier runs, numbered work items, experiment versions.
HISTORY = [
    r"\bissue[- ]?\d+",
    r"\bthe issue'?s?\b",  # "the target"
    r"\bsessions?\b",
    r"(?<![-\w])v[1-9]\b",  # the experiment labels v1..v8 (env ids end in -v0)
    r"\bearlier (runs?|versions?|figures?|reports?)\b",
    r"\bfirst version\b",
    r"\bfrom now on\b",
    r"\bwas tried first\b",
]


@pytest.mark.parametrize("path", [README, *PAGES], ids=lambda p: str(p.relative_to(ROOT)))
def test_no_development_history(path: Path) -> None:
    text = path.read_text()
    found = [(pat, m.group(0)) for pat in HISTORY for m in re.finditer(pat, text, re.I)]
    assert not found, found


@pytest.mark.parametrize("path", [README, *PAGES], ids=lambda p: str(p.relative_to(ROOT)))
def test_no_raw_sphinx_roles_in_pages(path: Path) -> None:
    assert not re.search(r":(class|func|meth|mod|data|attr|exc):`", path.read_text())


# ------------------------------------------------------------------------------------------------ the site
@pytest.fixture(scope="module")
def site(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """``mkdocs build --strict`` into a temporary folder (run from there, so its caches land there too)."""
    tmp = tmp_path_factory.mktemp("docs")
    out = tmp / "site"
    env = {**os.environ, "NO_MKDOCS_2_WARNING": "1"}
    proc = subprocess.run(
        [sys.executable, "-m", "mkdocs", "build", "--strict", "-f", str(ROOT / "mkdocs.yml"), "-d", str(out)],
        cwd=tmp, env=env, capture_output=True, text=True,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-4000:]
    return out


@pytest.mark.slow  # mkdocs build --strict; test_reference_is_generated_from_all checks the page text
def test_every_public_name_is_in_the_reference(site: Path) -> None:
    """Each name of each package's ``__all__`` is rendered (an anchor with its dotted path) and listed, with a link,
    on its package's reference page."""
    html = {p: (site / "reference" / p / "index.html").read_text() for p in reference.PACKAGES}
    rendered = "".join(html.values())
    missing = []
    for package in reference.PACKAGES:
        names = importlib.import_module(package).__all__
        assert names, package
        for name in names:
            path = reference.canonical_path(package, name)
            if f'id="{path}"' not in rendered or f"#{path}" not in html[package]:
                missing.append(f"{package}.{name} ({path})")
    assert not missing


def test_reference_is_generated_from_all() -> None:
    """A name added to ``__all__`` appears on the page without editing it."""
    page = reference.reference_page("flexarm_env")
    for name in importlib.import_module("flexarm_env").__all__:
        assert f"`flexarm_env.{name}`" in page


@pytest.mark.slow  # mkdocs build --strict; test_reference_is_generated_from_all checks the page text
def test_site_shows_no_raw_sphinx_roles(site: Path) -> None:
    role = re.compile(r":(class|func|meth|mod|data|attr|exc):(`|<code>)")
    offenders = [str(p.relative_to(site)) for p in site.rglob("*.html") if role.search(p.read_text())]
    assert not offenders


@pytest.mark.slow  # mkdocs build --strict; test_reference_is_generated_from_all checks the page text
def test_site_has_every_page(site: Path) -> None:
    nav = yaml.safe_load((ROOT / "mkdocs.yml").read_text().replace("!!python", "#"))["nav"]

    def leaves(item):
        if isinstance(item, str):
            yield item
        elif isinstance(item, dict):
            for v in item.values():
                yield from leaves(v)
        else:
            for v in item:
                yield from leaves(v)

    for src in leaves(nav):
        stem = src.rsplit(".", 1)[0]
        built = site / ("index.html" if stem == "index" else f"{stem.removesuffix('/index')}/index.html")
        assert built.exists(), src
    # FlexLinkEnv's docstring is its module's (``__doc__ = __doc__``): the env's user page is in the reference
    assert "Action space" in (site / "reference" / "flexarm_env" / "index.html").read_text()
    # the notebooks are rendered with their stored figures
    assert "data:image/png;base64" in (site / "notebooks" / "01_paper_reproduction" / "index.html").read_text()


# ------------------------------------------------------------------------------------------------ doctests
def _package_modules_with_examples() -> list[str]:
    """The modules of the four packages whose source holds a docstring example (imported only those: importing
    some modules has side effects, such as rl_zoo3 patching Gymnasium)."""
    names = []
    for package in reference.PACKAGES:
        for path in sorted((ROOT / package).rglob("*.py")):
            if ">>>" in path.read_text():
                rel = path.relative_to(ROOT).with_suffix("")
                parts = rel.parts[:-1] if rel.name == "__init__" else rel.parts
                names.append(".".join(parts))
    return names


def test_docstring_examples_run() -> None:
    modules = _package_modules_with_examples()
    assert "flexarm" in modules
    finder, runner = doctest.DocTestFinder(), doctest.DocTestRunner(optionflags=doctest.ELLIPSIS)
    for name in modules:
        for test in finder.find(importlib.import_module(name)):
            runner.run(test)
    result = runner.summarize(verbose=False)
    assert result.attempted >= 5 and result.failed == 0, result


def test_page_examples_run() -> None:
    """The ``pycon`` blocks of the README and the pages, each page's blocks run in one namespace."""
    parser, runner = doctest.DocTestParser(), doctest.DocTestRunner(optionflags=doctest.ELLIPSIS)
    for path in [README, *PAGES]:
        blocks = re.findall(r"```pycon\n(.*?)```", path.read_text(), re.S)
        if blocks:
            runner.run(parser.get_doctest("\n".join(blocks), {}, str(path.relative_to(ROOT)), str(path), 0))
    result = runner.summarize(verbose=False)
    assert result.attempted >= 5 and result.failed == 0, result


# ------------------------------------------------------------------------------------------------ packaging facts
def test_license_matches_the_declared_one() -> None:
    import tomllib

    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    assert project["license"] == "MIT"
    assert (ROOT / "LICENSE").read_text().startswith("MIT License")


def test_citation_names_the_software_and_the_paper() -> None:
    cff = yaml.safe_load((ROOT / "CITATION.cff").read_text())
    assert cff["cff-version"] == "1.2.0" and cff["type"] == "software"
    paper = cff["references"][0]
    assert paper["title"] == "A Simple Compound Control Method for Flexible-link Manipulator"
    assert [a["family-names"] for a in paper["authors"]] == ["Wang", "Yu", "Xu", "Xu"]
    import flexarm

    assert str(cff["version"]) == flexarm.__version__


def test_changelog_keeps_a_changelog_form() -> None:
    text = (ROOT / "CHANGELOG.md").read_text()
    assert text.startswith("# Changelog") and "## [Unreleased]" in text
    assert re.search(r"^## \[\d+\.\d+\.\d+\] - \d{4}-\d{2}-\d{2}$", text, re.M)


@pytest.mark.parametrize("env_id", ["FlexLink-v0", "FlexArm-v0", "FlexLinkResidual-v0"])
def test_registered_env_has_a_full_spec(env_id: str) -> None:
    import flexarm  # noqa: F401  (registers every env)

    spec = gym.spec(env_id)
    assert spec.entry_point and spec.vector_entry_point
    assert spec.max_episode_steps is not None


def test_the_residual_envs_time_limit_agrees_with_its_own_clock() -> None:
    """FlexLinkResidual-v0's registered limit (500 decisions) passes into the batched entry point, which ends an
    episode at whichever comes first, the limit or its own duration, as TimeLimit does on the single env."""
    pytest.importorskip("stable_baselines3")
    import flexarm  # noqa: F401

    def duration(**kw):
        envs = gym.make_vec("FlexLinkResidual-v0", num_envs=2, vectorization_mode="vector_entry_point", **kw)
        try:
            return envs.unwrapped.config.duration if hasattr(envs.unwrapped, "config") else envs.config.duration
        finally:
            envs.close()

    assert duration() == pytest.approx(5.0)
    assert duration(max_episode_steps=400) == pytest.approx(4.0)  # the limit first
    assert duration(duration=2.0) == pytest.approx(2.0)  # its own clock first (500 decisions = 5 s)
    with pytest.raises(ValueError, match="max_episode_steps"):
        duration(max_episode_steps=0)
