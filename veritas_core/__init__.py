"""VERITAS flywheel core library: envs, generators, planners, verifiers, stores.

A plain library: it never imports Prefect, so it can be used from notebooks, scripts and other orchestrators.
"""

__version__ = "0.1.0"
