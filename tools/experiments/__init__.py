"""The experiments behind ``map-eval``: the paper's protocols (``eval_paper``), robustness of maps
under corruption bursts (``eval_robustness``), perception, mapping, temporal, uncertainty,
interpretability and LiDAR evaluations, seed statistics (``seeds``) and their plots (``plots``).

The product — CLIs, the map-build pipeline, the rerun logger, the distributed build — lives one
level up in :mod:`evmap.tools`.
"""
