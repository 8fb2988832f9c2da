"""Pre- and post-processors of `veritas_flow`: LeRobot's default pipeline (normalise, batch, device; unnormalise)."""

from __future__ import annotations

from typing import Any

import torch
from lerobot.processor import PolicyAction, PolicyProcessorPipeline, make_default_pre_post_processors

from veritas_core.generators.flow_policy.configuration_veritas_flow import VeritasFlowConfig


def make_veritas_flow_pre_post_processors(
    config: VeritasFlowConfig, dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None
) -> tuple[
    PolicyProcessorPipeline[dict[str, Any], dict[str, Any]], PolicyProcessorPipeline[PolicyAction, PolicyAction]
]:
    return make_default_pre_post_processors(config, dataset_stats)
