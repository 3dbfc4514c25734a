# The documentation site: `pip install -e ".[docs]"`, then `mkdocs build --strict` (or
# `mkdocs serve`). The tutorials in docs/tutorials are jupytext percent scripts that are
# executed while the site is built, so their pages show the outputs; set
# TK_CASADI_QUICK=1 for their reduced size (what CI builds), TK_CASADI_DOCS_EXECUTE=false
# to render them without running them.
site_name: tk_casadi
site_description: Trapper Keeper transfer learning on PILCO-style GP models built as CasADi graphs
docs_dir: docs
site_dir: site
strict: true
hooks:
  - docs/hooks.py

theme:
  name: material
  features:
    - navigation.sections
    - content.code.copy

markdown_extensions:
  - admonition
  - tables
  - toc:
      permalink: true
  - pymdownx.superfences
  - pymdownx.highlight
  - pymdownx.arithmatex:
      generic: true

plugins:
  - search
  - mkdocs-jupyter:
      include: ["tutorials/*.py"]
      execute: !ENV [TK_CASADI_DOCS_EXECUTE, true]
      allow_errors: false
      include_source: true
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          options:
            docstring_style: numpy
            show_source: false
            show_root_heading: true
            members_order: source
            filters: ["!^_"]

nav:
  - Home: index.md
  - Tutorials:
      - A GP dynamics model as a CasADi graph: tutorials/gp_dynamics.py
      - PILCO on the cart-pole: tutorials/pilco_cartpole.py
      - Transfer to a heavier pole with Trapper Keeper: tutorials/transfer_cartpole.py
      - "Quadcopter to helicopter: transfer with a sparse GP": tutorials/quadcopter_helicopter.py
      - Exporting the policy and calling the generated C: tutorials/export_c.py
      - MPC with a transferred GP model: tutorials/mpc_gp.py
      - "Your own system: Gymnasium and CasADi ODE plants": tutorials/your_own_plant.py
  - Guides:
      - Trapper Keeper transfer: transfer.md
      - State constraints (chance constraints): constraints.md
      - Export: export.md
      - Developing: developing.md
  - Reference notes:
      - Architecture and formulas: architecture.md
      - Conventions: conventions.md
      - PILCO engine: pilco_engine.md
      - Aircraft models: aircraft_models.md
  - Studies:
      - Running the paper's studies: studies.md
      - Cart-pole swing-up: cartpole_swingup.md
  - API reference:
      - Gaussian processes: api/gp.md
      - Learning and policies: api/learning.md
      - Moment matching: api/moments.md
      - Export and pictures: api/export.md
      - Transfer and studies: api/transfer.md
      - Plants, validation, results, errors: api/core.md
      - "Your own plants: Gymnasium and ODE": api/plants.md
