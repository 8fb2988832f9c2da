import json
from pathlib import Path

import pytest
import typer
from typer.testing import CliRunner

from flows.cli import app

runner = CliRunner()
QUICKSTART = Path(__file__).resolve().parents[1] / "configs" / "quickstart.yaml"


def _command_paths(group, prefix: tuple[str, ...] = ()) -> list[tuple[str, ...]]:
    # Typer vendors its own click, so groups are recognised by their `commands`, not by class.
    paths = []
    for name, command in group.commands.items():
        paths.append((*prefix, name))
        if hasattr(command, "commands"):
            paths += _command_paths(command, (*prefix, name))
    return paths


ALL_COMMANDS = _command_paths(typer.main.get_command(app))


@pytest.mark.parametrize("path", ALL_COMMANDS, ids=" ".join)
def test_every_command_has_help(path):
    result = runner.invoke(app, [*path, "--help"])
    assert result.exit_code == 0, result.output
    assert "Usage" in result.output
    assert "--help" in result.output


def test_expected_commands_exist():
    assert {
        ("doctor",), ("config", "show"), ("bench", "render"), ("bench", "sim"), ("sim", "expert"),
        ("sim", "contact-sheet"), ("sim", "calibration"), ("demo",), ("flywheel",), ("schedule",), ("ui",),
        ("rounds",), ("lineage",),
    } <= set(ALL_COMMANDS)  # fmt: skip


def test_config_show_json_applies_overrides_and_hashes():
    base = json.loads(runner.invoke(app, ["config", "show", "-c", str(QUICKSTART), "--json"]).stdout)
    over = runner.invoke(app, ["config", "show", "-c", str(QUICKSTART), "--set", "steer.n=8", "--json"])
    assert over.exit_code == 0, over.output
    over = json.loads(over.stdout)
    assert base["config"]["steer"]["n"] == 5 and over["config"]["steer"]["n"] == 8
    assert base["config_hash"] != over["config_hash"]


def test_config_show_bad_key_exits_2_naming_key_and_file(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("name: bad\nverifier:\n  tauu: 3\n")
    result = runner.invoke(app, ["config", "show", "-c", str(bad)])
    assert result.exit_code == 2
    assert f"{bad}: unknown key 'verifier.tauu'; did you mean 'tau'?" in result.stderr


def test_config_show_missing_file_exits_2():
    result = runner.invoke(app, ["config", "show", "-c", "configs/does-not-exist.yaml"])
    assert result.exit_code == 2
    assert "config file not found: configs/does-not-exist.yaml" in result.stderr


def test_bench_render_json_reports_medians_and_ratio():
    result = runner.invoke(app, ["bench", "render", "--json", "--size", "32", "--frames", "4", "--rounds", "1"])
    assert result.exit_code == 0, result.output
    report = json.loads(result.stdout)
    assert report["no_shadows"]["n"] == 3 and report["shadows"]["n"] == 3
    assert report["no_shadows"]["median_ms"] > 0
    assert report["shadow_cost_ratio"] == pytest.approx(
        report["shadows"]["median_ms"] / report["no_shadows"]["median_ms"]
    )


def test_bench_sim_json_reports_throughput_for_1_and_2_workers_and_the_scaling_ratio():
    args = ["bench", "sim", "--json", "--block-steps", "3", "--blocks", "2", "--spawn-wait", "0"]
    result = runner.invoke(app, args)
    assert result.exit_code == 0, result.output
    report = json.loads(result.stdout)
    for key in ("no_render", "render"):
        one, two = report[key]["workers_1"]["steps_per_s"], report[key]["workers_2"]["steps_per_s"]
        assert one > 0 and two > 0
        assert report[key]["scaling_2_over_1"] == pytest.approx(two / one)
        assert report[key]["workers_2"]["block"]["n"] == 4  # 2 workers x 2 blocks


def test_bench_store_reads_the_same_rows_both_ways_and_reports_peak_memory():
    args = ["bench", "store", "--json", "--commits", "4", "--frame-kb", "1", "--wanted", "3", "--rounds", "1"]
    result = runner.invoke(app, args)
    assert result.exit_code == 0, result.output
    report = json.loads(result.stdout)
    assert report["store_episodes"] == 24 and report["rows"] == 3 * 30  # 3 episodes of 30 steps, either read
    assert report["filtered_scan"]["peak_rss_mb"] > 0 and report["whole_table"]["peak_rss_mb"] > 0
    assert report["memory_ratio"] == pytest.approx(
        report["whole_table"]["peak_rss_mb"] / report["filtered_scan"]["peak_rss_mb"]
    )


def test_sim_contact_sheet_writes_one_png_per_task(tmp_path):
    result = runner.invoke(app, ["sim", "contact-sheet", "--out", str(tmp_path), "--size", "64", "--json"])
    assert result.exit_code == 0, result.output
    sheets = json.loads(result.stdout)
    assert [s["task"] for s in sheets] == ["spoon_on_towel", "carrot_on_plate", "stack_cube", "eggplant_in_basket"]
    for sheet in sheets:
        assert sheet["success"]
        assert Path(sheet["path"]).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_sim_expert_json_reports_rates_with_intervals():
    result = runner.invoke(app, ["sim", "expert", "--fixed", "1", "--seeds", "2", "--workers", "0", "--json"])
    assert result.exit_code == 0, result.output
    report = json.loads(result.stdout)
    for entry in report["tasks"].values():
        assert entry["fixed"]["trials"] == 1 and entry["random"]["trials"] == 2
        assert entry["fixed"]["ci95_low"] <= entry["fixed"]["rate"] <= entry["fixed"]["ci95_high"]


def test_tables_are_plain_markdown_when_output_is_not_a_terminal():
    """A log file or a pipe gets Markdown rows, not box-drawing characters."""
    result = runner.invoke(app, ["doctor"])
    assert "│" not in result.output and "┃" not in result.output and "[green]" not in result.output
    assert "| check | status | detail | how to fix |" in result.output and "| python | ok |" in result.output


def test_a_round_row_fits_an_80_column_terminal():
    from rich.console import Console
    from rich.table import Table

    from flows.cli import _percent, markdown_table

    table = Table(title="round 1")
    for column in ("task", "base", "steered", "fine-tuned", "fine-tuned + steered"):
        table.add_column(column)
    cell = _percent({"rate": 0.285, "ci95_low": 0.222, "ci95_high": 0.354})
    assert cell == "28 [22, 35]"
    table.add_row("eggplant_in_basket", cell, cell, cell, cell)
    console = Console(width=80, record=True, force_terminal=True)
    console.print(table)
    assert all(len(line) <= 80 for line in console.export_text().splitlines())
    assert "|---|---|---|---|---|" in markdown_table(table)


def test_compare_checkpoints_pairs_two_policies_unsteered_episodes_by_layout(tmp_path):
    """b - a over the layouts both were evaluated on: steered episodes, other splits and a layout only one of them
    ran stay out of the pairs."""
    import copy

    from decoys import ExpertAmongDecoys

    from veritas_core.data.store import EpisodeStore
    from veritas_core.envs.tabletop.env import TabletopEnv
    from veritas_core.steering.episode import EpisodeSpec, run_steered_episode
    from veritas_core.verifiers import make_verifier

    env = TabletopEnv("stack_cube", image_size=32)
    record = run_steered_episode(env, ExpertAmongDecoys(env), make_verifier("first_sample"), None,
                                 EpisodeSpec("stack_cube", 0, None, sample_seed=0), n=2, exec_horizon=8)  # fmt: skip
    env.close()
    store = EpisodeStore(tmp_path / "store")

    def commit(checkpoint: str, outcomes: list[bool], n: int = 1, split: str = "eval") -> None:
        records = []
        for layout, success in enumerate(outcomes):
            clone = copy.deepcopy(record)
            clone.episode |= {"episode_id": f"{checkpoint}-{n}-{split}-{layout}", "label": f"stack_cube/{layout}",
                              "success": success, "n": n}  # fmt: skip
            for row in clone.steps:
                row["episode_id"] = clone.episode["episode_id"]
            records.append(clone)
        store.append(records, batch_id=f"{checkpoint}-{n}-{split}", round=0, split=split, checkpoint_id=checkpoint)

    commit("pretrain-a", [False, False, True, False])
    commit("pretrain-b", [True, False, True, True, True])  # a fifth layout a never ran
    commit("pretrain-b", [False] * 4, n=8)  # steered: not the policy's own rate
    commit("pretrain-a", [True] * 4, split="test")
    out = tmp_path / "compare.json"
    root = f"runtime.data_root={tmp_path}"
    result = runner.invoke(app, ["experiment", "compare-checkpoints", "-c", "configs/smoke.yaml", "--a", "pretrain-a",
                                 "--b", "pretrain-b", "--set", root, "--out", str(out)])  # fmt: skip
    assert result.exit_code == 0, result.output
    report = json.loads(out.read_text())
    overall = report["difference"]["overall"]
    assert overall["mean"] == pytest.approx(0.5) and overall["pairs"] == 4
    assert report["success"]["pretrain-b"]["overall"]["successes"] == 3  # over the four shared layouts
    assert report["command"].startswith("veritas experiment compare-checkpoints")
    missing = runner.invoke(app, ["experiment", "compare-checkpoints", "-c", "configs/smoke.yaml", "--a", "pretrain-a",
                                  "--b", "pretrain-c", "--set", root])  # fmt: skip
    assert missing.exit_code == 1 and "no unsteered eval episodes of pretrain-c" in missing.stderr


def test_reach_check_without_a_store_says_where_it_looked(tmp_path):
    result = runner.invoke(app, ["experiment", "reach-check", "-c", "configs/smoke.yaml", "--checkpoint",
                                 "pretrain-0000", "--set", f"runtime.data_root={tmp_path}"])  # fmt: skip
    assert result.exit_code == 1
    assert f"no episode store at {tmp_path / 'store'}" in result.stderr
