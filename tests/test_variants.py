"""Experiment variants (configs/variants/): named, listed, validated, and written as their summaries recorded."""

import pytest
from typer.testing import CliRunner

from flows.cli import app
from flows.cli.experiment import EXPERIMENT_NAMES
from flows.experiments import EXPERIMENTS as FLOWS
from veritas_core.pipeline.variants import EXPERIMENTS, VariantError, check_variant, load_variants, variant

runner = CliRunner()


def test_every_variant_loads_and_says_what_its_summary_recorded():
    assert set(EXPERIMENTS) == set(FLOWS) == set(EXPERIMENT_NAMES)
    variants = load_variants()
    assert len(variants) >= 30
    for name, v in variants.items():
        check_variant(v)  # the profile with its overrides validates today
        recorded = v.recorded()
        if recorded is not None:  # written as its summary's command recorded it: word for word
            assert recorded["command"] == v.command(), name


def test_a_bad_variant_file_names_the_file_and_the_field(tmp_path):
    (tmp_path / "a.yaml").write_text("mine:\n  config: configs/smoke.yaml\n")
    with pytest.raises(VariantError, match=r"a\.yaml: mine: experiment: Field required"):
        load_variants(tmp_path)
    (tmp_path / "a.yaml").write_text("mine:\n  experiment: verifier\n  config: configs/smoke.yaml\n")
    with pytest.raises(VariantError, match=r"mine\.experiment: 'verifier' is none of verifiers, n-sweep"):
        load_variants(tmp_path)
    (tmp_path / "a.yaml").write_text("mine:\n  experiment: n-sweep\n  config: configs/smoke.yaml\n"
                                     "  set: [steer.n=0]\n")  # fmt: skip
    (tmp_path / "b.yaml").write_text("mine:\n  experiment: rounds\n  config: configs/smoke.yaml\n")
    with pytest.raises(VariantError, match=r"variant 'mine' is also written in a\.yaml"):
        load_variants(tmp_path)
    (tmp_path / "b.yaml").unlink()
    with pytest.raises(VariantError, match=r"(?s)a\.yaml: mine: .*--set steer\.n=0: steer\.n"):
        check_variant(variant("mine", tmp_path))
    with pytest.raises(VariantError, match=r"no variant named 'yours'.*written: mine"):
        variant("yours", tmp_path)


def test_the_cli_lists_a_variant_and_prints_the_command_it_stands_for():
    listed = runner.invoke(app, ["experiment", "variants", "--json"])
    assert listed.exit_code == 0 and "verifiers-pixels-test" in listed.stdout
    printed = runner.invoke(app, ["experiment", "variant", "verifiers-pixels-test", "--print", "--set", "seed=3"])
    assert printed.exit_code == 0
    assert printed.stdout.strip() == variant("verifiers-pixels-test").command(["seed=3"])
    assert printed.stdout.startswith("veritas experiment run verifiers -c configs/pixels.yaml --set name=pixels-test")
    unknown = runner.invoke(app, ["experiment", "variant", "nope"])
    assert unknown.exit_code == 2 and "no variant named 'nope'" in unknown.stderr
