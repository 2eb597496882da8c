site_name: retinatorch
site_description: Differentiable, batched PyTorch layers for the human eye's initial visual encoding
site_dir: site
docs_dir: docs

theme:
  name: material
  font: false
  features:
    - navigation.sections
    - content.code.copy

nav:
  - Home: index.md
  - Conventions: conventions.md
  - Examples: examples.md
  - Design notes: design.md
  - Batch evaluation on many processes: distributed.md
  - Midget RGCs: rgc.md
  - Contrast sensitivity (computational observer): psychophysics.md
  - API reference:
      - Spectral core, colorimetry, α-opic quantities, observers and units: reference/spectral.md
      - Scenes and displays: reference/scene.md
      - Optics: reference/optics.md
      - Receptor mosaics (cones, rods, melanopsin): reference/mosaic.md
      - Photocurrent: reference/photocurrent.md
      - Midget retinal ganglion cells: reference/rgc.md
      - Front end: reference/frontend.md
      - Psychophysics (computational observer): reference/psychophysics.md
      - Augmentation: reference/augmentation.md
      - Batch evaluation: reference/evaluate.md
      - Datasets: reference/datasets.md
  - Changelog: changelog.md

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
      check_paths: true

extra_javascript:
  - javascripts/mathjax.js
  # MathJax itself is loaded by the browser when a page is viewed (the build needs no network)
  - https://cdn.jsdelivr.net/npm/mathjax@3/es5/tex-mml-chtml.js

# the griffe extension below is build tooling, not a page
exclude_docs: |
  /_ext/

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
              # parameters are documented in prose (units, shapes) rather than annotated
              warn_missing_types: false
            members_order: source
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            show_signature_annotations: true
            separate_signature: true
            merge_init_into_class: true
            filters: public  # a module's __all__ where it has one, else the names without a leading underscore
            heading_level: 2
            # the docstrings' Sphinx math and cross-reference roles, as Markdown (docs/_ext/rst_to_markdown.py)
            extensions:
              - docs/_ext/rst_to_markdown.py:RSTToMarkdown
