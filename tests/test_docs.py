"""The documentation: the README's shape and its test command, no development history in the user pages, the
strict mkdocs build with an API reference that covers every public name, and the examples in the docstrings and
pages run as doctests."""

from __future__ import annotations

import doctest
import functools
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
# Building the site takes 20 s to a minute here, so the tests on the built HTML are in the slow tier; each has a
# cheap check beside it in the default tier (the configuration, the generated reference pages, the names).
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


MATH = re.compile(r"\$[^$\n]*\\[A-Za-z]+[^$\n]*\$|\\\(|\\\[|\$\$")  # $..\cmd..$, \(, \[, $$: LaTeX


def _text_outside_code(html: str) -> str:
    html = re.sub(r"<(code|pre|script|style)\b.*?</\1>", " ", html, flags=re.S)
    return re.sub(r"<[^>]+>", " ", html)


@pytest.mark.slow
def test_every_page_with_math_loads_a_math_typesetter(site: Path) -> None:
    """A page whose text holds LaTeX loads MathJax from a non-empty source; no page has an empty script source (the
    notebooks' MathJax tag had one: raw LaTeX on the page)."""
    with_math = []
    for page in sorted(site.rglob("*.html")):
        html = page.read_text()
        assert '<script src="">' not in html and "<script src=''>" not in html, page
        if MATH.search(_text_outside_code(html)):
            with_math.append(page.relative_to(site))
            sources = re.findall(r'<script[^>]*\bsrc="([^"]*)"', html)
            assert any("mathjax" in src.lower() and "://" in src for src in sources), page
    assert Path("notebooks/01_paper_reproduction/index.html") in with_math  # the check is not vacuous


def test_the_notebooks_math_has_a_typesetter_configured() -> None:
    """The cheap check beside it: the notebooks hold LaTeX, and mkdocs-jupyter is given MathJax's URL (its default
    is an empty one); the Markdown pages hold none (nothing on them would typeset it)."""
    plugins = yaml.safe_load((ROOT / "mkdocs.yml").read_text().replace("!!python", "#"))["plugins"]
    jupyter = next(p["mkdocs-jupyter"] for p in plugins if isinstance(p, dict) and "mkdocs-jupyter" in p)
    assert jupyter["custom_mathjax_url"].startswith("https://") and "mathjax" in jupyter["custom_mathjax_url"].lower()
    assert any(MATH.search(nb.read_text()) for nb in reference.notebooks())
    for page in PAGES:
        text = re.sub(r"```.*?```|`[^`]*`", " ", page.read_text(), flags=re.S)
        assert not MATH.search(text), page


@pytest.mark.slow
def test_reference_examples_are_code_blocks(site: Path) -> None:
    """A docstring's ``>>>`` example is a highlighted code block, never Markdown's nested quotes."""
    html = (site / "reference" / "flexarm" / "index.html").read_text()
    assert html.count("&gt;&gt;&gt;") >= 10
    assert not re.search(r"<blockquote>(?:(?!</blockquote>).)*&gt;&gt;", html, re.S)
    examples = re.findall(r'<div class="highlight"><pre>(?:(?!</pre>).)*&gt;&gt;&gt;', html, re.S)
    assert len(examples) >= 2  # the one-link and the two-link examples


def test_docstring_examples_become_fenced_blocks() -> None:
    import flexarm

    hooks = importlib.util.spec_from_file_location("flexarm_docs_roles", ROOT / "docs" / "_hooks" / "sphinx_roles.py")
    roles = importlib.util.module_from_spec(hooks)
    hooks.loader.exec_module(roles)
    text = roles.markdown(flexarm.__doc__)
    assert text.count("```pycon") == 2 and roles.markdown(text) == text  # idempotent
    for block in re.findall(r"```pycon\n(.*?)```", text, re.S):
        assert block.lstrip().startswith(">>>")


@functools.cache
def _definitions() -> dict[str, list[str]]:
    """Name -> the dotted paths of the classes, functions and data the four packages define under it."""
    index: dict[str, list[str]] = {}
    for top in reference._modules().values():
        for mod in reference._walk(top):
            for name, member in mod.members.items():
                if not member.is_alias and not member.is_module:
                    index.setdefault(name, []).append(f"{mod.path}.{name}")
    return index


def _module_level(name: str) -> list[str]:
    return _definitions().get(name, [])


@functools.cache
def _mentioned_names() -> dict[str, list[str]]:
    """Every name of the four packages that the CLI can run (the classes behind its controller names), the
    README's tables and docs/competitors.md mention: ``{what: [the paths that define it]}``."""
    readme_tables = "\n".join(line for line in README.read_text().splitlines() if line.startswith("|"))
    texts = [readme_tables, (ROOT / "docs" / "competitors.md").read_text()]
    out: dict[str, list[str]] = {}
    for text in texts:
        for token in re.findall(r"`([A-Za-z_][A-Za-z0-9_.]*)`", text):
            for part in token.split("."):
                if _module_level(part):
                    out[token] = _module_level(part)
                    break
    for name in _cli_controller_classes():
        out[f"flexarm evaluate/compare: {name}"] = _module_level(name)
    return out


def _cli_controller_classes() -> set[str]:
    """The classes the controller names of ``flexarm evaluate`` and ``flexarm compare`` build (each on the env it
    runs on), with the observers and bases inside them, the ILC and the residual policy."""
    from baselines.competitors import COMPETITORS

    names = {"ILCController", "ResidualPolicy"}
    for competitor in COMPETITORS.values():
        if competitor.installed:
            ctrl = competitor.build(gym.make("FlexLink-v0", observation=competitor.observation))
            parts = [ctrl, *(getattr(ctrl, a, None) for a in ("observer", "disturbance_observer", "base"))]
            names |= {type(p).__name__ for p in parts if p is not None}
    return names


def test_every_name_the_cli_the_readme_and_the_competitors_page_mention_is_public() -> None:
    """The cheap check beside the next one: each such name is exported by a package (so the reference renders it)."""
    public = set()
    for package in reference.PACKAGES:
        members = reference._modules()[package].members
        for name in reference.public_names(package):
            member = members.get(name)
            if member is not None and member.is_alias:
                public.add(member.final_target.path)
            else:  # defined there, or exported lazily (PEP 562) from the one module that defines it
                public.update(_module_level(name))
    names = _mentioned_names()
    assert "NMPCController" in names and "HubDisturbanceObserver" in names and any("ILC" in k for k in names)
    missing = {k: v for k, v in names.items() if not set(v) & public}
    assert not missing


@pytest.mark.slow
def test_every_name_the_cli_the_readme_and_the_competitors_page_mention_has_a_reference_entry(site: Path) -> None:
    rendered = "".join((site / "reference" / p / "index.html").read_text() for p in reference.PACKAGES)
    missing = {k: v for k, v in _mentioned_names().items() if not any(f'id="{path}"' in rendered for path in v)}
    assert not missing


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


def _python_blocks(path: Path) -> list[str]:
    return re.findall(r"```python\n(.*?)```", path.read_text(), re.S)


# pages whose snippets run a whole episode or build a batch of 1024 envs (about 20 s each here): the slow tier
SLOW_SNIPPETS = {"README.md", "two_link.md"}


@pytest.mark.parametrize(
    "path",
    [pytest.param(p, marks=pytest.mark.slow) if p.name in SLOW_SNIPPETS else p
     for p in [README, *PAGES] if _python_blocks(p)],
    ids=lambda p: str(p.relative_to(ROOT)),
)  # fmt: skip
def test_page_python_snippets_run(path: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Every ``python`` block of the README and of every page of the site runs, a page's blocks in order in one
    namespace (as a reader pastes them), in a scratch folder."""
    monkeypatch.chdir(tmp_path)
    namespace: dict[str, object] = {"__name__": "__snippet__"}
    for i, block in enumerate(_python_blocks(path)):
        exec(compile(block, f"{path.relative_to(ROOT)} block {i}", "exec"), namespace)  # noqa: S102


def test_env_ids_are_every_registered_env_and_the_arm_is_at_the_front_door() -> None:
    import flexarm
    import flexarm_env

    ours = sorted(k for k, spec in gym.registry.items() if str(spec.entry_point).split(".")[0] in reference.PACKAGES)
    assert sorted(flexarm.ENV_IDS) == ours and "FlexArm-v0" in ours
    for name in ("ArmParams", "LinkParams", "FlexArmEnv", "FlexArmVectorEnv"):
        assert name in flexarm.__all__ and getattr(flexarm, name) is getattr(flexarm_env, name)
    doc = flexarm.__doc__
    assert "one-link manipulator" not in doc and "FlexArm-v0" in doc and "ARM_ENV_ID" in doc
    for page in ("index.md", "getting-started.md"):
        text = (ROOT / "docs" / page).read_text()
        assert "Placeholder" not in text and 'gym.make("FlexArm-v0"' in text and 'gym.make("FlexLink-v0"' in text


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


@pytest.mark.parametrize("env_id", ["FlexLink-v0", "FlexArm-v0", "FlexLinkResidual-v0", "FlexArmResidual-v0"])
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
