site_name: flexarm
site_description: Flexible-link manipulator simulators (one link and n links), the singular-perturbation composite controller and residual RL
# the public host is not settled yet (see pyproject.toml's [project.urls])
site_url: https://flexarm.github.io/flexarm/
repo_url: https://github.com/flexarm/flexarm
edit_uri: ""
docs_dir: docs
strict: true
exclude_docs: |
  _*
not_in_nav: |
  results/*
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn

theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
    - search.highlight

hooks:
  - docs/_hooks/reference.py

plugins:
  - search
  - autorefs
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: numpy
            docstring_options:
              warn_unknown_params: false
              warn_missing_types: false
            extensions:
              - docs/_hooks/sphinx_roles.py:SphinxRoles
              - docs/_hooks/sphinx_roles.py:ModuleDocstringClasses
            heading_level: 2
            show_root_heading: true
            show_root_full_path: false
            show_root_members_full_path: false
            show_symbol_type_heading: true
            show_symbol_type_toc: true
            show_source: false
            show_signature_annotations: true
            separate_signature: true
            signature_crossrefs: false
            merge_init_into_class: true
            members_order: source
            filters: ["!^_"]
            show_if_no_docstring: false
  - mkdocs-jupyter:
      include: ["notebooks/*.ipynb"]
      execute: false
      include_source: true
      # the notebooks' math (nbconvert's template configures MathJax 2); without a URL the script's src is empty
      custom_mathjax_url: "https://cdn.jsdelivr.net/npm/mathjax@2.7.9/MathJax.js?config=TeX-AMS_CHTML-full,Safe"

markdown_extensions:
  - admonition
  - attr_list
  - md_in_html
  - tables
  - toc:
      permalink: true
  - pymdownx.details
  - pymdownx.superfences

nav:
  - Home: index.md
  - Getting started: getting-started.md
  - The model: model.md
  - Controllers:
      - The composite controller: controllers.md
      - The two-link arm: two_link.md
      - Classical competitors: competitors.md
  - Scenarios: scenarios.md
  - Residual RL: residual_rl.md
  - Measured outputs: output_feedback.md
  - Scaling out: scaling-out.md
  - Benchmarks: benchmarks.md
  - API reference:
      - reference/index.md
      - flexarm: reference/flexarm.md
      - flexarm_env: reference/flexarm_env.md
      - baselines: reference/baselines.md
      - agents: reference/agents.md
  - Notebooks:
      - The paper, step by step: notebooks/01_paper_reproduction.ipynb
      - Residual RL: notebooks/02_residual_rl.ipynb
  - Changelog: changelog.md
