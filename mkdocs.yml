# The documentation site: `mkdocs serve` (live preview) or `mkdocs build` (into site/); needs `pip install -e ".[docs]"`.
# Strict by default: a warning (broken link, unresolved cross-reference, missing snippet) fails the build.
site_name: torchrl_sorl
site_description: SORL (offline RL with shortcut-model policies and test-time scaling) as TorchRL modules
docs_dir: docs
site_dir: site
strict: true
exclude_docs: |
  _ext/
  tutorials/*.py

validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn

theme:
  name: material
  font: false          # no web fonts: the site builds and reads offline
  features:
    - navigation.sections
    - navigation.top
    - navigation.indexes
    - content.code.copy
    - search.highlight

extra_css:
  - stylesheets/extra.css

plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [., examples/sorl]   # examples/sorl: sorl_lab, the studies' code (not installed)
          options:
            docstring_style: google
            docstring_options:
              warn_missing_types: false   # types come from the signatures' annotations
            extensions:
              - docs/_ext/sphinx_roles.py
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            show_symbol_type_heading: true
            show_symbol_type_toc: true
            heading_level: 2
            members_order: source
            merge_init_into_class: true
            separate_signature: true
            show_signature_annotations: true
            signature_crossrefs: true
            docstring_section_style: table
            filters: ["!^_"]

markdown_extensions:
  - admonition
  - attr_list
  - tables
  - toc:
      permalink: true
  - pymdownx.details
  - pymdownx.highlight
  - pymdownx.inlinehilite
  - pymdownx.superfences
  - pymdownx.snippets:
      base_path: [.]
      check_paths: true

nav:
  - Home: index.md
  - Tutorials:
      - SORLLoss in your own loop: tutorials/loss_in_your_loop.md
      - Actors in a TorchRL rollout or Collector: tutorials/actors_in_torchrl.md
      - Dataset, Hydra trainer and the scaling report: tutorials/train_and_scale.md
  - Guide:
      - Architecture: architecture.md
      - SORL terms and deviations: sorl.md
      - Offline data: data.md
      - Evaluation and checkpoints: evaluation.md
      - The Hydra trainer: trainer.md
      - "Sweeps: the paper's grid on a laptop or a cluster": sweeps.md
      - SORL in TorchRL's trainer: torchrl_trainer.md
      - Validation: validation.md
      - Fast paths (fused update, bf16, CUDA graphs, fast actors): fast_path.md
      - Deploy a policy (torch.export, AOTInductor, ONNX): export.md
  - Results:
      - results/index.md
      - "The main job: what it prints, what it took": results/main_job.md
      - Embedded default (M x N): results/default/scaling.md
      - "Matched-budget study: optimiser modes, BC, authors": results/fidelity/fidelity.md
      - "Best-of-N collapse study: the plan": results/fidelity/collapse_plan.md
      - "Best-of-N collapse study: results so far": results/fidelity/collapse.md
      - "Best-of-N ranking rules: the plan": results/verifier/plan.md
      - "Best-of-N ranking rules: results": results/verifier/verifier.md
      - "Best-of-N ranking rules: round 2": results/verifier/round2/verifier.md
      - "Why best-of-N collapses": results/verifier/why.md
      - "SORL, FQL and BC at the default's budget": results/baselines/baselines.md
      - Success vs M along a long run: results/long_run/long_run.md
      - Sequential extrapolation: results/extrapolation/extrapolation.md
      - "Sequential scaling on a CPU: the search plan": results/sequential_scaling/plan.md
      - "Sequential scaling on a CPU: the screening": results/sequential_scaling/sequential_scaling.md
      - "Sequential scaling on a CPU: the demo": results/sequential_scaling_demo/demo.md
      - "Sequential scaling on a CPU: the demo's M x N report": results/sequential_scaling_demo/scaling.md
      - "Adaptive steps per state: the plan": results/adaptive/plan.md
      - "Adaptive steps per state: results": results/adaptive/adaptive.md
      - Benchmarks: results/benchmarks.md
  - API reference:
      - api/index.md
      - Modules and actors: api/modules.md
      - Losses: api/objectives.md
      - Baselines (FQL): api/baselines.md
      - Data: api/data.md
      - Trainer: api/trainer.md
      - TorchRL trainer: api/algorithms.md
      - Environments and evaluation: api/evaluation.md
      - Export: api/export.md
      - Scaling report: api/scaling.md
      - Checkpoints: api/checkpoint.md
      - "Study code (sorl_lab, not installed)": api/lab.md
