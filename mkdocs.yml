site_name: presist
site_description: Persistence-aware structure-from-motion relocalization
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
  - pymdownx.highlight
  - pymdownx.superfences
  - pymdownx.details
  - pymdownx.snippets:
      base_path: [!relative $config_dir]  # ARCHITECTURE.md, CHANGELOG.md beside mkdocs.yml
      check_paths: true
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn
exclude_docs: |
  results/**/*.md
nav:
  - Overview: index.md
  - Getting started: getting-started.md
  - The demo: demo.md
  - Use it in your pipeline: integration.md
  - Python API: api.md
  - CLI reference: cli.md
  - How it works:
      - Method: method.md
      - Data formats: data-formats.md
      - Architecture: architecture.md
  - Survival priors:
      - Prior sources: priors.md
      - PreSIST-Vis: vis.md
      - "PreSIST-Vis: adapting to a map's evidence": vis-adapt.md
      - PreSIST-Lang: lang.md
      - Evaluating priors: evaluation.md
  - The evidence loop: evidence.md
  - Long-term maintenance: maintenance.md
  - Evidence over weeks: evidence-weeks.md
  - SLAM back-end: slam.md
  - Ray clusters: ray.md
  - Seeing the map: show.md
  - Measured:
      - Query speed and scale: speed.md
      - Benchmarks: benchmarks.md
      - Map quality: map-quality.md
      - "The anchor: ExMaps, PROSAC, the threshold": anchor.md
  - The synthetic store: synthetic-store.md
  - Changelog: changelog.md
