site_name: granmpc
site_description: Combined robust and stochastic MPC for models of different granularity
docs_dir: docs
site_dir: site
strict: true
nav:
  - Home: index.md
  - The method: method.md
  - Statuses: statuses.md
  - Guarantees: guarantees.md
  - Scenario format: scenario-format.md
  - Sweep format: sweep-format.md
  - Architecture: architecture.md
  - Performance: performance.md
  - Tried and rejected: rejected.md
  - The paper's study: paper_report.md
  - The envelope of the R+SMPC methods: envelope_report.md
  - API reference:
      - Models: api/models.md
      - Sets and invariant sets: api/sets.md
      - Horizon, cost and constraints: api/horizon.md
      - Controller and options: api/controller.md
      - Closed loops: api/simulate.md
      - The QP: api/qp.md
      - QP back-ends: api/solvers.md
      - Errors: api/errors.md
markdown_extensions:
  - tables
  - toc:
      permalink: true
  - pymdownx.arithmatex:
      generic: true
  - pymdownx.superfences
plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: [src]
          options:
            docstring_style: numpy
            show_source: false
            show_root_heading: true
            members_order: source
            filters: ["!^_"]
            show_if_no_docstring: false
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn
