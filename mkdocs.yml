site_name: cte_jax
site_description: Differentiable, batched pulmonary hemodynamics in JAX (Colebank et al. 2021)
repo_name: cte_jax
strict: true
theme:
  name: material
  features:
    - navigation.sections
    - content.code.copy
markdown_extensions:
  - admonition
  - toc:
      permalink: true
  - pymdownx.arithmatex:
      generic: true
  - pymdownx.superfences
  - tables
extra_javascript:
  - https://unpkg.com/mathjax@3/es5/tex-mml-chtml.js
plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          options:
            docstring_style: google
            docstring_options:
              warn_unknown_params: false
              warn_missing_types: false
            show_source: false
            show_root_heading: true
            members_order: source
            show_signature_annotations: true
            separate_signature: true
nav:
  - Home: index.md
  - Getting started in Python: python.md
  - "Model types: Case → CaseModel → Model": models.md
  - Reproducing Colebank 2021: reproduction.md
  - Network and topology: network.md
  - Default case: default_case.md
  - Readers and writers: readers.md
  - Inflow: inflow.md
  - Wall law: wall.md
  - Structured tree: tree.md
  - Solver: solver.md
  - Lesion models: lesions.md
  - Scenarios: scenarios.md
  - Analysis: analysis.md
  - Virtual BPA: bpa.md
  - BPA ranking under uncertainty: uncertain_bpa.md
  - Searches on a cluster: cluster.md
  - Selection and inference: select_infer.md
  - Global sensitivity (Sobol): gsa.md
  - Bayesian calibration (NUTS): posterior.md
  - "Worked example: calibrate, then rank under uncertainty": uncertain_example.md
  - Conventions: conventions.md
  - Command line: cli.md
  - Output files: outputs.md
  - Example notebooks: notebooks.md
  - Gallery: gallery.md
