site_name: qcsane
site_description: QC_SANE, robust and energy-efficient continuous control with spiking actor ensembles and quantile critics
docs_dir: docs
site_dir: site
strict: true
theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
    - search.highlight
  palette:
    - scheme: default
      primary: indigo
markdown_extensions:
  - admonition
  - attr_list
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
          paths: [src]
          options:
            extensions:
              - scripts/griffe_sphinx_roles.py:SphinxRoles
            docstring_style: sphinx
            show_source: false
            show_root_heading: true
            show_root_full_path: false
            members_order: source
            show_signature_annotations: true
            separate_signature: true
            filters: ["!^_"]
validation:
  nav:
    omitted_files: warn
    not_found: warn
  links:
    not_found: warn
    anchors: warn
    absolute_links: warn
    unrecognized_links: warn
not_in_nav: |
  /results/**/*.md
nav:
  - Home: index.md
  - Getting started:
      - Install: getting-started/install.md
      - Quickstart: getting-started/quickstart.md
      - Your own environment: getting-started/custom-env.md
  - User guide:
      - The Python API: guide/api.md
      - Training and resuming: guide/training.md
      - Runtimes and backends: guide/runtimes.md
      - Speed: speed.md
      - Sweeps: guide/sweeps.md
      - Studies: guide/studies.md
      - Energy and deployment: guide/energy.md
      - Deploying a trained actor: deploy.md
      - Trained agents: guide/zoo.md
  - The paper:
      - The model and the paper: paper/model.md
      - Reproducing the paper: paper/reproducing.md
  - Results:
      - What the studies found: findings.md
      - Learning and robustness: results.md
      - The ablation: results/ablation.md
      - HalfCheetah: results/halfcheetah.md
      - Reacher: results/reacher.md
      - Attacks and shifts: results/attacks.md
  - API reference:
      - QCSANE: reference/qcsane.md
      - Config and Runtime: reference/config.md
      - Model: reference/model.md
      - Neurons: reference/neurons.md
      - Evaluation: reference/evaluation.md
      - Export and deployment: reference/export.md
      - Trained agents: reference/zoo.md
  - Architecture:
      - The layout and its layers: architecture.md
      - Contributing: contributing.md
