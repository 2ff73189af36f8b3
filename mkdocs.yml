site_name: lrmpc_jax
site_description: JAX-accelerated, differentiable linearized min-max robust MPC (LRMPC) with the Droop photobioreactor benchmark
docs_dir: docs
strict: true

theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - navigation.indexes
    - search.suggest
    - search.highlight
    - content.code.copy
  palette:
    - scheme: default
      primary: teal
      toggle:
        icon: material/brightness-7
        name: Dark mode
    - scheme: slate
      primary: teal
      toggle:
        icon: material/brightness-4
        name: Light mode

markdown_extensions:
  - admonition
  - attr_list
  - footnotes
  - tables
  - toc:
      permalink: true
  - pymdownx.arithmatex:
      generic: true
  - pymdownx.details
  - pymdownx.highlight
  - pymdownx.inlinehilite
  - pymdownx.superfences

extra_javascript:
  - javascripts/mathjax.js
  - https://unpkg.com/mathjax@3/es5/tex-mml-chtml.js

plugins:
  - search
  - mkdocs-jupyter:
      execute: false
      include_source: true
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: ["."]
          options:
            docstring_style: google
            docstring_options:
              ignore_init_summary: true
              warn_missing_types: false
              warn_unknown_params: false
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            show_symbol_type_heading: true
            show_symbol_type_toc: true
            show_signature_annotations: false
            separate_signature: true
            members_order: source
            filters: ["!^_"]
            heading_level: 2
            merge_init_into_class: true
            show_if_no_docstring: false

nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Theory: theory.md
  - How-to:
      - Your own model: how-to/own-model.md
      - Several inputs and outputs, with state constraints: how-to/constraints.md
      - Monte-Carlo studies: how-to/monte-carlo.md
      - Tuning V and W by gradient: how-to/tuning.md
      - Offset-free tracking (integral action): how-to/integral-action.md
      - Soft sensor (EKF): how-to/ekf.md
      - Time to first result (compilation): how-to/compile-time.md
      - Running on a cluster (several processes): how-to/cluster.md
      - Faults, plant health, adaptive plant: how-to/faults.md
  - Results: results.md
  - CSTR case study: cstr.md
  - Against do-mpc and CasADi/IPOPT: peers.md
  - Notebooks:
      - Reproducing the paper: notebooks/01_reproduce_paper.ipynb
      - Vectorised Monte-Carlo: notebooks/02_monte_carlo.ipynb
      - Tuning by gradient: notebooks/03_tuning.ipynb
      - The CSTR with constraints: notebooks/04_cstr.ipynb
  - API reference:
      - api/index.md
      - Model and problem: api/model-problem.md
      - Integration and sensitivities: api/integrate-sensitivity.md
      - Solvers: api/solvers.md
      - Controllers: api/controllers.md
      - Closed loop: api/simulate.md
      - Monte-Carlo: api/montecarlo.md
      - Estimation: api/estimate.md
      - Tuning: api/tuning.md
      - Status codes: api/results.md
      - Droop case study: api/droop.md
      - CSTR case study: api/cstr.md
