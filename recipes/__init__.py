"""The recipes ``crit-evolve`` and ``crit-libero`` ship with: one folder per recipe (``config.yaml``
and its config groups, the baseline checkpoint, ``train_baseline.py``).

Installed as the package data of ``torchrl_crit.recipes``; ``shared/`` holds the config groups
every evolve recipe uses (``collector/ray``, ``logger/csv``, ``optim/adam``), found through each
recipe's ``hydra.searchpath``.
"""
