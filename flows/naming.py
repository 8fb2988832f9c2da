"""Flow run names that say what runs, `<flow>-<profile>[-round-<k>]` (e.g. `experiment-verifiers-paper`,
`flywheel-quickstart-round-2`), so the Prefect UI's run list reads without opening each run; Prefect's default is a
random adjective-animal pair. Names need not be unique: the UI tells runs apart by start time and id."""

from __future__ import annotations

from collections.abc import Callable


def named_after(flow: str) -> Callable[[], str]:
    """A `flow_run_name` callable for a flow whose parameters carry the resolved config (as `config`)."""

    def name() -> str:
        from prefect.runtime import flow_run

        parameters = flow_run.parameters or {}
        config = parameters.get("config") or {}
        parts = [flow, str(config.get("name", "unnamed"))]
        if parameters.get("round_k") is not None:
            parts.append(f"round-{parameters['round_k']}")
        return "-".join(parts)

    return name
