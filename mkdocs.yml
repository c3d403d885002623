site_name: safe_marl
site_description: Safe multi-agent reinforcement learning on TorchRL
docs_dir: docs
strict: true

# Not pages: the hooks and scripts that build the site and its figures, and the notes files that the results
# scripts paste at the head of their pages (--notes-file).
exclude_docs: |
  _hooks/
  *.py
  __pycache__/
  results/*_notes.md
  results/converged/notes.md
  results/baselines_v1/notes.md

hooks:
  - docs/_hooks/pending_pages.py

# Every broken link, missing anchor or page left out of the nav fails the strict build.
validation:
  nav:
    omitted_files: warn
    not_found: warn
    absolute_links: warn
  links:
    not_found: warn
    anchors: warn
    absolute_links: warn
    unrecognized_links: warn

theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
    - search.highlight

plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: google
            docstring_options:
              warn_missing_types: false   # many arguments carry their type in the docstring's shapes only
            extensions:
              - docs/_hooks/griffe_split_names.py
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            show_signature_annotations: true
            separate_signature: true
            members_order: source
            filters: ["!^_"]
            merge_init_into_class: true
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
  - javascripts/mathjax.js
  - https://unpkg.com/mathjax@3/es5/tex-mml-chtml.js

nav:
  - Home: index.md
  - Getting started: getting_started.md
  - Concepts:
      - The reach arena: concepts/arena.md
      - The safe env contract: env_contract.md
      - Safety layers: concepts/safety_layers.md
      - The joint projection: concepts/joint_projection.md
      - Learners: concepts/learners.md
      - Design and semantics: design.md
  - How-to:
      - Sweeps and launchers: howto/sweeps.md
      - Loggers and W&B: howto/loggers.md
      - Resume a run: howto/resume.md
      - Bring your own env: howto/own_env.md
      - Plain TorchRL: torchrl_example.md
      - VMAS tasks: vmas.md
      - The layer as an env transform: safety_transform.md
      - Gymnasium and PettingZoo: howto/interop.md
  - Reference:
      - Configuration: reference/configuration.md
      - Protocols: reference/protocols.md
      - Reproduction: reference/reproduction.md
      - Run folders and metrics: reference/run_folders.md
      - Benchmarks: reference/benchmarks.md
      - API:
          - safe_marl.envs: reference/api/envs.md
          - safe_marl.safety: reference/api/safety.md
          - safe_marl.contract: reference/api/contract.md
          - safe_marl.run: reference/api/run.md
          - safe_marl.algorithms: reference/api/algorithms.md
          - safe_marl.training: reference/api/training.md
          - safe_marl.interop: reference/api/interop.md
  - Results:
      - Overview: results_overview.md
      - The thesis's claims: results/report.md
      - Lagrangian baselines: results/baselines.md
      - Lagrangian baselines, tuning: results/baselines_tuning.md
      - Lagrangian baselines (v1, thesis protocol): results/baselines_v1/baselines.md
      - Many agents: results/scaling.md
      - Converged constraint models: results/converged/report.md
      - Two agents, joint layer: results/joint_two/report.md
      - VMAS navigation: results/vmas.md
