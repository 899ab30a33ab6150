site_name: persp_jax
site_description: >-
  Differentiable perspective transforms in JAX: closed-form 4-point homographies, image warping
  and photometric corner refinement.
strict: true

theme:
  name: material
  features:
    - navigation.sections
    - navigation.indexes
    - navigation.top
    - content.code.copy
    - search.suggest
  font: false  # the system's fonts: the site loads nothing from other servers
  palette:
    - scheme: default
      primary: indigo
      accent: indigo

nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Conventions: conventions.md
  - The paper: paper.md
  - How the refinement works: refinement.md
  - Command line: cli.md
  - Benchmarks: benchmarks.md
  # One line per notebook: docs/notebooks is a link to the repository's notebooks/ folder, so a
  # new notebook needs only its line here (tests/test_docs.py checks that each one has it).
  - Notebooks:
      - The paper, worked: notebooks/01_paper_worked.ipynb
      - Differentiable warping: notebooks/02_differentiable_warping.ipynb
      - Corner refinement: notebooks/03_corner_refinement.ipynb
      - Training a homography layer: notebooks/04_homography_layer_training.ipynb
      - From matches to corners: notebooks/05_matches_to_corners.ipynb
  # One `::: persp_jax.NAME` entry per public name (tests/test_docs.py checks them).
  - API reference:
      - api/index.md
      - Homographies: api/homographies.md
      - Images: api/images.md
      - Refinement: api/refinement.md

hooks:
  - docs/hooks/cli_help.py

exclude_docs: |
  /hooks/
  /scripts/

plugins:
  - search
  - mkdocs-jupyter:
      execute: false
      include_source: true
      ignore_h1_titles: true
  - mkdocstrings:
      handlers:
        python:
          paths: [.]
          options:
            extensions:
              - docs/hooks/griffe_docs.py
            docstring_style: null
            show_root_heading: true
            show_root_full_path: true
            show_source: false
            show_signature_annotations: true
            separate_signature: true
            line_length: 100
            members_order: source
            show_if_no_docstring: false
            filters: ["!^_"]
            heading_level: 2

markdown_extensions:
  - admonition
  - attr_list
  - md_in_html
  - tables
  - toc:
      permalink: true
  - pymdownx.details
  - pymdownx.superfences
  - pymdownx.highlight
  - pymdownx.inlinehilite
  - pymdownx.snippets:
      base_path: [.]
      check_paths: true

extra_css:
  - stylesheets/extra.css
