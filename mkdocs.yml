site_name: jaxdea
site_description: A differentiable simulator, identifier and controller-design bench for the dielectric elastomer cardiac-assist tube, in JAX.
repo_name: jaxdea
docs_dir: docs
site_dir: site
strict: true

theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
  palette:
    - scheme: default
      primary: indigo

markdown_extensions:
  - admonition
  - tables
  - toc:
      permalink: true
  - pymdownx.arithmatex:
      generic: true
  - pymdownx.superfences
  - pymdownx.snippets:
      base_path: ["."]
      check_paths: true

extra_javascript:
  - https://cdn.jsdelivr.net/npm/mathjax@3/es5/tex-mml-chtml.js

plugins:
  - search
  - mkdocs-jupyter:
      execute: false
      include_source: true
  - mkdocstrings:
      handlers:
        python:
          options:
            docstring_style: google
            show_root_heading: true
            show_root_full_path: true
            show_source: false
            show_signature_annotations: true
            separate_signature: true
            members_order: source
            heading_level: 2
            merge_init_into_class: true
            filters: ["!^_"]

nav:
  - Home: index.md
  - Getting started: getting-started.md
  - User guide:
      - The model: model.md
      - The virtual rig and records: rig-and-records.md
      - Identification: identification.md
      - Control: control.md
      - Tuning and robustness: tuning-robustness.md
      - Beyond the paper: beyond-the-paper.md
      - Experiment design: experiment-design.md
      - Numerics: numerics.md
  - Notebooks:
      - Identification: notebooks/identification.ipynb
      - Robustness: notebooks/robustness.ipynb
      - Tuning: notebooks/tuning.ipynb
  - A reproduce run: reproduce/report.md
  - Benchmarks: benchmarks.md
  - Architecture: architecture.md
  - API reference:
      - Model and parameters: api/model.md
      - Statics: api/statics.md
      - Simulation and inputs: api/simulation.md
      - Virtual rig and records: api/rig.md
      - Identification: api/identification.md
      - Control and observers: api/control.md
      - Tuning and robustness: api/tuning.md
      - Experiment design: api/design.md
      - Heartbeat: api/heart.md
      - Workflow, runtime and errors: api/runtime.md
  - Changelog: changelog.md
