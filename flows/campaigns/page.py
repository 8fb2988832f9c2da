"""The reliability page's summary table (docs/reliability.md): one row per campaign (kills, damage, outages,
fuzz), then one row per damage and outage case, from the campaigns' committed summaries."""

from __future__ import annotations


def markdown(kills: dict | None, damage: dict | None, outages: dict | None, fuzz: dict | None) -> str:
    """One row per campaign, then one row per damage and outage case."""
    rows = ["| campaign | tried | outcome | target (0 lost, 0 duplicated, 0 undetected) |", "|---|---|---|---|"]
    if kills:
        ok = not (kills["episodes_lost"] or kills["episodes_duplicated"] or kills["outputs_invalid"])
        rows.append(f"| kills (`veritas reliability kills`) | {kills['kills_tried']} | {kills['kills_landed']} "
                    f"landed and resumed; {kills['episodes_lost']} of {kills['episodes_expected']} episodes lost, "
                    f"{kills['episodes_duplicated']} duplicated, {kills['outputs_invalid']} outputs invalid | "
                    f"{'met' if ok else 'NOT met'} |")  # fmt: skip
    if damage:
        ok = not damage["undetected"] and not damage["episodes_lost"]
        rows.append(f"| damage (`veritas reliability damage`) | {damage['cases_tried']} | {damage['detected']} "
                    f"detected, naming the file; {damage['repaired']} of {damage['repairable']} repairable repaired; "
                    f"{damage['episodes_lost']} committed episodes lost ({damage['set_aside_named']} set aside by "
                    f"name) | {'met' if ok else 'NOT met'} |")  # fmt: skip
    if outages:
        ok = outages["runs_finished"] == outages["cases_tried"] and not outages["episodes_lost"]
        rows.append(f"| outside services (`veritas reliability outages`) | {outages['cases_tried']} | "
                    f"{outages['runs_finished']} runs finished; {outages['without_plan']} episodes without a plan, "
                    f"{outages['without_plan_reported']} counted apart in the reports; {outages['episodes_lost']} "
                    f"lost | {'met' if ok else 'NOT met'} |")  # fmt: skip
    if fuzz:
        rows.append(f"| fuzzed configs (`veritas reliability fuzz`) | {fuzz['configs_tried']} | "
                    f"{fuzz['rejected_by_name']} rejected naming the key, {fuzz['accepted_and_usable']} accepted and "
                    f"usable, {fuzz['crashes']} crashes | {'met' if not fuzz['crashes'] else 'NOT met'} |")  # fmt: skip
    out = ["\n".join(rows)]
    if damage:
        lines = ["| damage | file | detected | repaired | seconds |", "|---|---|---|---|---|"]
        for c in damage["cases"]:
            if not c.get("repairable"):
                fix = c.get("fix") or ""
                repaired = fix if fix.startswith("no safe repair") else f"no safe repair: {fix}"
            elif not c.get("repaired"):
                repaired = "NO"
            elif c.get("disk"):
                repaired = f"yes: built once space was freed ({c['disk'].split(' (')[0]})"
            elif "set_aside_named" in c:
                repaired = (f"yes: `--repair` restored the last intact version; {c['set_aside_named']} episode(s) "
                            "set aside by name")  # fmt: skip
            else:
                ran = sorted({name.split("-")[0] for name in c.get("steps_rerun", [])})
                repaired = ("yes: folder deleted, the same flywheel command rerun"
                            + (f" (not cached: {', '.join(ran)})" if ran else ""))  # fmt: skip
            lines.append(f"| {c['case']} | `{c['file']}` | {'yes' if c['detected'] else 'NO'} | {repaired} | "
                         f"{c['seconds']} |")  # fmt: skip
        out.append("\n".join(lines))
    if outages:
        lines = ["| outage | finished | steered episodes without a plan (reported) | lost | duplicated | seconds |",
                 "|---|---|---|---|---|---|"]  # fmt: skip
        for c in outages["cases"]:
            planless = "-"
            if "episodes" in c and "plan_error" in c:  # of the episodes that asked for a plan (steered ones)
                planless = f"{c['plan_error']} of {c['plan_error'] + c['planned']} ({c['plan_errors_reported']})"
            lines.append(f"| {c['case']} | {'yes' if c['finished'] else 'NO'} | {planless} | "
                         f"{c.get('episodes_lost', '-')} | {c.get('episodes_duplicated', '-')} | "
                         f"{c.get('seconds', '-')} |")  # fmt: skip
        out.append("\n".join(lines))
    return "\n\n".join(out)
