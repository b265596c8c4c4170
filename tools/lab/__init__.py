"""The lab: the experiments behind ``map-eval`` (the paper's protocols ``eval_paper``, robustness
under corruption bursts ``eval_robustness``, the semantic benchmark ``eval_semantic``, perception,
mapping, temporal, uncertainty, interpretability and LiDAR evaluations, seed statistics ``seeds``),
the benchmarks behind ``map-bench`` (``bench``, and ``bench_docs`` that writes their tables into
the docs) and their plots (``plots``).

Only the two commands over it (:mod:`evmap.tools.cli.evaluate`, :mod:`evmap.tools.cli.bench`)
import it; the product — the commands, the map-build pipeline, the rerun logger, the distributed
build — lives one level up in :mod:`evmap.tools` and never imports the lab.
"""
