"""Reading the runs: statistics, the failure taxonomy, the privileged audit, round and experiment reports, the
committed results. Nothing here runs an episode."""

# the registered analyses of the store (registry.py): imported here so that any use of the registry sees them
from veritas_core.analysis import analyses as _registered  # noqa: F401 - registration
