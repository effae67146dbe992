site_name: ultmodel_jax
site_description: A differentiable, batched JAX simulator of the ULT-model one-legged upright-trunk hopper
repo_name: ultmodel_jax
docs_dir: docs
site_dir: site
strict: true
theme:
  name: material
  features:
    - navigation.sections
    - content.code.copy
nav:
  - Home: index.md
  - The model: model.md
  - Simulating: simulate.md
  - Steps-to-fall maps: sweeps.md
  - Limit cycles: cycles.md
  - Gain tuning: tuning.md
  - Gain presets: presets.md
  - The gait atlas: atlas.md
  - Uneven ground: uneven.md
  - The paper's experiments: paper.md
  - Choosing a solver: solvers.md
  - Command line: cli.md
  - Benchmarks: benchmarks.md
  - API reference: api.md
  - Developer notes: developer.md
markdown_extensions:
  - admonition
  - tables
  - toc:
      permalink: true
  - pymdownx.superfences
  - pymdownx.highlight
plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: null
            show_source: false
            show_root_heading: true
            members_order: source
            filters: ["!^_"]
validation:
  nav:
    omitted_files: warn
  links:
    not_found: warn
    anchors: warn
    absolute_links: warn
    unrecognized_links: warn
