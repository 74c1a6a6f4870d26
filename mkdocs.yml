site_name: moec-jax
site_description: MoEC, a Memory-Routed Mixture-of-Experts Controller, reproduced in JAX on VoxelCraft, a pure-JAX voxel world
docs_dir: docs
exclude_docs: |
  _ext/
site_dir: site
strict: true
validation:
  links:
    anchors: warn
    unrecognized_links: warn

theme:
  name: material
  palette:
    - media: "(prefers-color-scheme: light)"
      scheme: default
      primary: indigo
      accent: indigo
      toggle:
        icon: material/brightness-7
        name: Switch to dark mode
    - media: "(prefers-color-scheme: dark)"
      scheme: slate
      primary: indigo
      accent: indigo
      toggle:
        icon: material/brightness-4
        name: Switch to light mode
  features:
    - navigation.sections
    - navigation.top
    - navigation.indexes
    - search.suggest
    - search.highlight
    - content.code.copy

extra_css:
  - stylesheets/extra.css

plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [.]
          options:
            extensions:
              - docs/_ext/plain_docstrings.py:PlainDocstrings
            docstring_style: google
            docstring_options:
              warn_unknown_params: false
              warn_missing_types: false
              returns_multiple_items: false
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            show_symbol_type_heading: true
            show_symbol_type_toc: true
            members_order: source
            filters: ["!^_"]
            show_if_no_docstring: false
            heading_level: 2
            merge_init_into_class: true
            separate_signature: true
            show_signature_annotations: false

markdown_extensions:
  - admonition
  - tables
  - attr_list
  - md_in_html
  - toc:
      permalink: true
  - pymdownx.details
  - pymdownx.superfences
  - pymdownx.highlight:
      anchor_linenums: true
  - pymdownx.inlinehilite

nav:
  - Home: index.md
  - VoxelCraft: voxelcraft.md
  - The method: method.md
  - Command line: cli.md
  - Results: results.md
  - Benchmarks: benchmarks.md
  - Architecture: architecture.md
  - Research record:
      - research/index.md
      - The build-up:
          - Teacher, planner, solvability: research/teacher.md
          - Networks, PPO, checkpoints: research/controller-networks.md
          - The base controller: research/base-controller.md
          - Renderer, clips, encoder: research/renderer-encoder.md
          - Controller scan and judge: research/controller-scan.md
          - MoEC end to end: research/moec-end-to-end.md
          - Studies of monolithic control: research/studies.md
          - Tests: research/tests.md
      - The experts record:
          - Two rounds (12-17 to 12-20): research/experts-1-two-rounds.md
          - More rounds, merging (12-21): research/experts-2-rounds-and-merging.md
          - Three rounds (12-23 to 12-24): research/experts-3-three-rounds.md
          - 32 PPO updates (12-24): research/experts-4-32-updates.md
      - The context-shift track (12-24): research/context-shift.md
      - Experts that learn their context (12-24): research/expert-learner.md
  - API reference:
      - api/index.md
      - envs: api/envs.md
      - moec_jax.core: api/core.md
      - moec_jax.nets: api/nets.md
      - moec_jax.rl: api/rl.md
      - moec_jax.scripted: api/scripted.md
      - moec_jax.control: api/control.md
      - moec_jax.adapt: api/adapt.md
      - moec_jax.infra: api/infra.md
