"""`veritas_flow`: a small flow-matching action-chunk policy written to LeRobot's `PreTrainedPolicy` interface.

It is a LeRobot plugin: importing this package registers the policy type, so the real `lerobot-train` trains it
(`--policy.type=veritas_flow --policy.discover_packages_path=veritas_core.generators.flow_policy`) and
`get_policy_class` / `make_pre_post_processors` load its checkpoints. LeRobot finds the modelling and processor
modules by its naming convention (configuration_* -> modeling_*, processor_*).
"""

from veritas_core.generators.flow_policy.configuration_veritas_flow import VeritasFlowConfig

__all__ = ["VeritasFlowConfig"]
