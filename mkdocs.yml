site_name: formation_jax
site_description: Satellite formation flying under J2 in JAX
docs_dir: docs
strict: true
# With strict, a link to a missing page or heading fails the build.
validation:
  links:
    not_found: warn
    anchors: warn

theme:
  name: material
  features:
    - navigation.sections
    - navigation.expand
    - content.code.copy
    - toc.follow

exclude_docs: |
  _api_pages.py
  gen_pages.py
  hooks.py
  __pycache__/

hooks:
  - docs/hooks.py

plugins:
  - search
  - gen-files:
      scripts:
        - docs/gen_pages.py
  - mkdocs-jupyter:
      # CI already executes the notebooks with nbmake; the site shows their stored outputs.
      execute: false
      include_source: true
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: null
            show_root_heading: true
            show_root_full_path: true
            show_source: false
            show_signature_annotations: true
            separate_signature: true
            members_order: source
            show_if_no_docstring: false
            heading_level: 2

markdown_extensions:
  - admonition
  - attr_list
  - tables
  - toc:
      permalink: true
  - pymdownx.arithmatex:
      generic: true
  - pymdownx.highlight
  - pymdownx.superfences
  - pymdownx.details

extra_javascript:
  - https://unpkg.com/mathjax@3/es5/tex-mml-chtml.js

nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Concepts:
      - Frames and conventions: concepts/frames.md
      - The leader state: concepts/leader-state.md
      - Units and precision: concepts/units-precision.md
  - How-to guides:
      - Design a bounded formation: howto/design.md
      - Run a Monte Carlo campaign: howto/monte-carlo.md
      - Compute a state transition matrix: howto/stm.md
      - Start fast (compilation cache): howto/warm-starts.md
      - Validate against an external tool: howto/validate-external.md
  - Accuracy: accuracy.md
  - Examples: []
  - API reference: []
  - Changelog: changelog.md
