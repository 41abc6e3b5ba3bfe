"""The project's own study code, beside the studies and outside the installed ``torchrl_sorl`` package.

What only the studies and their reports need, imported by the scripts in ``examples/sorl/`` (a script's folder
is on ``sys.path``: ``from sorl_lab.seeds import t_interval``) and, through ``pyproject.toml``'s pytest
``pythonpath``, by the tests:

- :mod:`sorl_lab.seeds`: mean and 95% Student-t interval over seeds, CSV / markdown / plot of such cells
  (``study.py``);
- :mod:`sorl_lab.sweep_runs`: a Hydra sweep's jobs (finished / unfinished / failed / missing);
  :mod:`sorl_lab.paper_table`: the paper-style table over them (``aggregate.py``); :mod:`sorl_lab.published`:
  the paper's published numbers. SORL: Espinosa-Dice et al., arXiv 2505.22866;
- :mod:`sorl_lab.dataset_stats`: an OGBench file's statistics, to compare a generated dataset with OGBench's
  (``compare_dataset.py``).

Examples:
    >>> from sorl_lab.paper_table import write_sweep_report
    >>> from sorl_lab.sweep_runs import find_runs
"""
