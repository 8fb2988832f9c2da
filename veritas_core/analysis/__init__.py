"""Reading the runs: statistics, the failure taxonomy, the privileged audit, round and experiment reports, the
committed results. Nothing here runs an episode."""
