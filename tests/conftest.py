"""Test-wide setup: the project environment and one torch thread, before any test module imports a heavy library."""

import os

from veritas_core.runtime_env import apply_project_env

# Measured here: on 2 shared cores, torch with 2 threads can be 20x slower than with 1.
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")
apply_project_env()
