# The documentation site: `pip install -e ".[docs]" && mkdocs build --strict` (CI runs it, so a broken
# link or API reference fails); `mkdocs serve` previews it. The pages are docs/*.md as they read on GitHub.
site_name: matbp-envs
site_description: RL environments for "Large Population Games on Constrained Unreliable Networks"
docs_dir: docs
site_dir: site
strict: true
# files of docs/ that are no pages of the site
exclude_docs: |
  sync.py
  models/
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
  palette:
    - scheme: default
      toggle:
        icon: material/brightness-7
        name: dark mode
    - scheme: slate
      toggle:
        icon: material/brightness-4
        name: light mode

nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Environments:
      - matbp/Scheduling-v0: envs/scheduling.md
      - The vector env: envs/scheduling-vector.md
      - consensus_v0: envs/consensus.md
  - Networks and policies: policies.md
  - RL how-to: rl.md
  - Command line: cli.md
  - Results:
      - Results: results.md
      - RL comparison table: baselines/results.md
      - Training experiments: experiments.md
  - Theory: theory.md
  - Design:
      - Design: design.md
      - Simulation cores and speed: cores.md
  - API reference: api.md
  - Development:
      - Testing: development/testing.md
      - Mutation scores: development/mutation.md

markdown_extensions:
  - admonition
  - tables
  - toc:
      permalink: true
      # GitHub's heading anchors, so that one link works on GitHub and on the site
      slugify: !!python/object/apply:pymdownx.slugs.slugify {kwds: {case: lower}}
  - pymdownx.arithmatex:
      generic: true
  - pymdownx.highlight
  - pymdownx.superfences:
      custom_fences:
        - name: math
          class: arithmatex
          format: !!python/object/apply:pymdownx.arithmatex.arithmatex_fenced_format {kwds: {mode: generic}}

extra_javascript:
  - javascripts/mathjax.js
  - https://unpkg.com/mathjax@3/es5/tex-mml-chtml.js

plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: google
            # the signatures carry the types; the docstrings do not repeat them
            docstring_options: {warn_missing_types: false}
            show_source: false
            show_root_heading: true
            members_order: source
            filters: ["!^_"]
