site_name: fluorotwin
site_description: 3D knowledge of named anatomy from a few casually acquired C-arm X-ray images.
repo_url: https://github.com/fluorotwin/fluorotwin
docs_dir: docs
strict: true

theme:
  name: readthedocs

markdown_extensions:
  - admonition
  - tables
  - toc:
      permalink: true

plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          options:
            docstring_style: numpy
            docstring_options:
              # Dataclass and pydantic fields are documented as class "Parameters"; prose after a section
              # is kept as prose. Neither is an error worth failing a strict build for.
              warn_unknown_params: false
              warn_missing_types: false
            show_source: false
            show_root_heading: true
            members_order: source
            merge_init_into_class: true
            filters: ["!^_"]

nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Conventions: conventions.md
  - Architecture: architecture.md
  - Method: method.md
  - Safety: safety.md
  - Speech: speech.md
  - Benchmarks: benchmarks.md
  - Evaluation: evaluation.md
  - API reference:
      - Geometry: api/geometry.md
      - Grids and views: api/grid.md
      - Fusion and reconstructions: api/fusion.md
      - Digital twin: api/twin.md
      - Anatomy: api/anatomy.md
      - Segmenters: api/segment.md
      - Phantoms: api/phantom.md
      - Metrics and evaluation: api/evaluation.md
      - Files (io): api/io.md
      - Pictures (viz): api/viz.md
      - Command layer: api/command.md
      - Command line: api/cli.md
