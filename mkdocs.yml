# The documentation site: `make docs` builds it into site/ (mkdocs build --strict), `make docs-serve`
# serves it with live reload. Offline: no web fonts, no external scripts, local search only.
site_name: legibility
site_description: A study server for legible robot trajectories, with simulated and human observers
docs_dir: docs
site_dir: site
# plain .html files, so site/ can also be read straight from the file system
use_directory_urls: false

theme:
  name: material
  font: false
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
    - toc.follow

plugins:
  - search

markdown_extensions:
  - admonition
  - attr_list
  - def_list
  - tables
  - toc:
      permalink: true
  - pymdownx.superfences
  - pymdownx.details

validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn

nav:
  - Home: index.md
  - Quick start: quickstart.md
  - Running a study:
      - A study end to end: running-a-study.md
      - The study builder: builder.md
      - Study configuration: study-configuration.md
      - Identity, concurrency and limits: identity.md
      - Data protection: data-protection.md
  - Reference:
      - The method: method.md
      - Continuous workspaces (planes): plane.md
      - Policy shaping and partial knowledge: policy-shaping.md
      - Reproducing the paper: reproducing.md
      - HTTP API: http-api.md
      - Command line: cli.md
      - Analysis: analysis.md
  - Deployment:
      - "One server: TLS, workers, logs": deployment.md
      - Monitoring: monitoring.md
      - Backups: backups.md
      - "PostgreSQL with several workers": storage.md
  - Internals:
      - Architecture: architecture.md
      - Where this implementation chooses: choices.md
      - Benchmarks: benchmarks.md
