"""Trace planning: the paper's plan formats, their validation and repair, a VLM client, and planners.

Each planner registers itself in `planners.PLANNER_REGISTRY` from the module that defines it; importing the
package imports them all, so the registry is full whichever planning module is imported first, and `make_planner`
needs no import of its own (no module pair imports each other).
"""

from veritas_core.planning import oracle, planners  # noqa: F401  fill the planner registry
