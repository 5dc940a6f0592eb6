site_name: racjax
site_description: Robust arm configuration (RAC) maps of manipulators on flexible bodies, in JAX
repo_name: racjax
docs_dir: docs
exclude_docs: |
  hooks/

strict: true
theme:
  name: material
  features:
    - navigation.sections
    - content.code.copy
markdown_extensions:
  - admonition
  - tables
  - toc:
      permalink: true
  - pymdownx.superfences
  - pymdownx.snippets:
      base_path: ["."]
      check_paths: true
hooks:
  - docs/hooks/cli_reference.py
plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: [src]
          options:
            docstring_style: google
            show_source: false
            show_root_heading: true
            heading_level: 3
            members_order: source
            docstring_options:
              warn_unknown_params: false
              warn_missing_types: false
nav:
  - Home: index.md
  - Theory and conventions: theory.md
  - Guide:
      - Core API: api-guide.md
      - Your robot: robots.md
      - General arms: general-arms.md
      - Redundancy resolution: redundancy.md
      - Mapping the workspace: mapping.md
      - Map files, resume and crash safety: maps.md
      - Maps on several processes and machines: distributed.md
      - Lookup tables and design gradients: lookup-design.md
      - Tracking with a scheduled arm angle: tracking.md
      - MuJoCo as a second judge: mujoco.md
      - Reproducing the paper: paper.md
      - Figure gallery: figures.md
      - Precision: precision.md
      - Configuration: configuration.md
      - Troubleshooting: troubleshooting.md
  - Benchmarks: benchmarks.md
  - Reference:
      - Command line: cli.md
      - Python API: api.md
  - Changelog: changelog.md
