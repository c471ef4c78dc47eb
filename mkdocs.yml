site_name: pam-envs
# What `evaluate.py benchmark --output docs --run benchmark` writes beside the committed report, and the tables
# experiments/exo_tracking.py and exo_bound.py write for docs/exo.md (which holds copies): not pages of the site.
exclude_docs: |
  benchmark/report.html
  benchmark/episodes.csv
  exo/tracking.md
  exo/bound.md
site_description: Gymnasium environments for MPC and RL on a pneumatic artificial muscle exoskeleton and a DC motor
docs_dir: docs
site_dir: site
# Page links end in .html, so the built site also reads from disk (file://) and in the headless-browser test.
use_directory_urls: false
strict: true

theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
    - search.highlight
  palette:
    primary: indigo

plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [.]
          options:
            extensions:
              - tools/griffe_sphinx_roles.py:SphinxRoles
            docstring_style: numpy
            show_root_heading: true
            show_root_full_path: true
            show_source: false
            members_order: source
            heading_level: 2
            show_signature_annotations: true
            separate_signature: true
            filters: ["!^_"]
            show_if_no_docstring: true

markdown_extensions:
  - tables
  - admonition
  - attr_list
  - toc:
      permalink: true
  - pymdownx.highlight
  - pymdownx.superfences

validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn

nav:
  - Home: index.md
  - Getting started: getting-started.md
  - User guide:
      - Envs: envs.md
      - EMG references: emg.md
      - Controllers: controllers.md
      - Reinforcement learning: rl.md
      - Robustness: robustness.md
      - Safety filter: safety-filter.md
      - Nonlinear muscle: nonlinear.md
      - Elbow exoskeleton: exo.md
      - C export: c-export.md
      - Ray: ray.md
      - Speed: speed.md
  - Results:
      - Benchmark (pam-bench-v2): benchmark/report.md
      - MPC vs RL: mpc-vs-rl.md
      - The report's experiments: report.md
  - Security: security.md
  - Design:
      - Design: design.md
      - Code layout: layout.md
  - API reference:
      - Envs: api/envs.md
      - References and EMG: api/references.md
      - Evaluation: api/evaluation.md
      - Controllers: api/controllers.md
      - MPC: api/mpc.md
      - Safety filter: api/safety.md
      - C export: api/export.md
      - Training: api/training.md
      - Command lines: api/cli.md
