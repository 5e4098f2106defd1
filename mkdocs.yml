site_name: tlismni_jax
site_description: A differentiable JAX simulator of constrained rigid and flexible multibody systems (TLISMNI).
docs_dir: docs
strict: true
validation:
  anchors: warn
  unrecognized_links: warn
watch:
  - tlismni_jax
  - benchmarks/README.md
  - notebooks
  - scripts/docs_hooks.py
  - benchmarks/stability.py  # the figures' plotting functions
  - benchmarks/scaling.py
  - benchmarks/peers/run.py

theme:
  name: material
  features:
    - content.code.copy
    - navigation.sections
    - toc.follow

nav:
  - Home: index.md
  - Getting started: getting-started.md
  - User guide:
      - Mechanisms: mechanisms.md
      - Flexible bodies: flexible-bodies.md
      - Solvers: solvers.md
      - Gradients and identification: gradients.md
      - Sweeps, devices and long runs: sweeps.md
  - The method: method.md
  - Validation: validation.md
  - Benchmarks: benchmarks.md
  - API reference:
      - Models: api/models.md
      - Solvers: api/solvers.md
      - Running: api/running.md
      - Analysis and identification: api/analysis.md
  - Notebooks:
      - Rigid pendulum: notebooks/01_rigid_pendulum.ipynb
      - Flexible pendulum: notebooks/02_flexible_pendulum.ipynb
      - Speed against accuracy: notebooks/03_speed_vs_accuracy.ipynb
      - Parameter identification: notebooks/04_parameter_identification.ipynb
      - Parameter sweeps: notebooks/05_parameter_sweeps.ipynb

markdown_extensions:
  - admonition
  - attr_list
  - md_in_html
  - tables
  - toc:
      permalink: true
  - pymdownx.arithmatex:
      generic: true
  - pymdownx.highlight
  - pymdownx.superfences
  - pymdownx.snippets:
      base_path: ["."]
      check_paths: true

extra_javascript:
  - javascripts/mathjax.js
  - https://cdn.jsdelivr.net/npm/mathjax@3/es5/tex-mml-chtml.js

plugins:
  - search
  - autorefs
  - mkdocstrings:
      handlers:
        python:
          paths: ["."]
          options:
            docstring_style: null
            show_source: false
            show_root_heading: true
            show_root_full_path: false
            heading_level: 3
            members_order: source
            filters: ["!^_"]
            show_signature_annotations: false
            separate_signature: true
  - mkdocs-jupyter:
      execute: false
      include: ["notebooks/*.ipynb"]
      include_source: true
      cache: false

hooks:
  - scripts/docs_hooks.py
