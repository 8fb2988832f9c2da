from pathlib import Path

import pytest

from veritas_core.config import ConfigError, ExperimentConfig, config_hash, load_config, parse_override

CONFIGS = Path(__file__).resolve().parents[1] / "configs"


def write(tmp_path: Path, text: str, name: str = "exp.yaml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


@pytest.mark.parametrize("path", sorted(CONFIGS.glob("*.yaml")), ids=lambda p: p.name)
def test_every_shipped_config_validates(path):
    config = load_config(path)
    assert config.name == path.stem


def test_defaults_follow_the_paper(tmp_path):
    config = load_config(write(tmp_path, "name: x\n"))
    assert config.steer.n == 5
    assert config.finetune.lr == pytest.approx(5e-5)
    assert set(config.sim.tasks) == {"spoon_on_towel", "carrot_on_plate", "stack_cube", "eggplant_in_basket"}


def test_name_defaults_to_the_file_stem(tmp_path):
    assert load_config(write(tmp_path, "seed: 3\n", "my_exp.yaml")).name == "my_exp"


def test_unknown_key_names_the_key_the_file_and_a_suggestion(tmp_path):
    path = write(tmp_path, "name: x\nsteer:\n  nn: 8\n")
    with pytest.raises(ConfigError) as err:
        load_config(path)
    message = str(err.value)
    assert str(path) in message
    assert "steer.nn" in message
    assert "did you mean 'n'" in message


def test_unknown_section_is_rejected(tmp_path):
    path = write(tmp_path, "name: x\nsteering:\n  n: 8\n")
    with pytest.raises(ConfigError, match=r"unknown key 'steering'; did you mean 'steer'"):
        load_config(path)


def test_wrong_type_names_the_key_the_file_and_the_value(tmp_path):
    path = write(tmp_path, "name: x\nsteer:\n  n: eight\n")
    with pytest.raises(ConfigError) as err:
        load_config(path)
    message = str(err.value)
    assert f"{path}: steer.n:" in message
    assert "'eight'" in message


def test_out_of_range_value_is_rejected(tmp_path):
    with pytest.raises(ConfigError, match=r"verifier\.alpha"):
        load_config(write(tmp_path, "name: x\nverifier:\n  alpha: 1.5\n"))


def test_missing_file_names_the_file(tmp_path):
    missing = tmp_path / "nope.yaml"
    with pytest.raises(ConfigError, match=r"config file not found: .*nope\.yaml"):
        load_config(missing)


def test_invalid_yaml_and_duplicate_keys_name_the_file(tmp_path):
    bad = write(tmp_path, "name: x\nsteer: [unclosed\n", "bad.yaml")
    with pytest.raises(ConfigError, match=r"bad\.yaml: not valid YAML"):
        load_config(bad)
    dup = write(tmp_path, "name: x\nsteer:\n  n: 4\n  n: 8\n", "dup.yaml")
    with pytest.raises(ConfigError, match=r"dup\.yaml: not valid YAML.*duplicate key 'n'"):
        load_config(dup)


def test_top_level_must_be_a_mapping(tmp_path):
    with pytest.raises(ConfigError, match="top level must be a mapping"):
        load_config(write(tmp_path, "- a\n- b\n"))


def test_overrides_apply_on_top_of_the_file(tmp_path):
    path = write(tmp_path, "name: x\nsteer:\n  n: 4\n")
    config = load_config(path, ["steer.n=8", "verifier.params.depth_aware=true", "sim.tasks=[stack_cube]"])
    assert config.steer.n == 8
    assert config.verifier.params == {"depth_aware": True}
    assert config.sim.tasks == ("stack_cube",)


def test_a_verifier_parameter_the_verifier_does_not_take_is_refused(tmp_path):
    """It would otherwise pass validation and fail at the first episode, an hour into a flywheel."""
    path = write(tmp_path, "name: x\n")
    with pytest.raises(ConfigError, match=r"verifier 'veritas' has no parameter 'gripper_aware' \(params: form"):
        load_config(path, ["verifier.params.gripper_aware=true"])
    with pytest.raises(ConfigError, match=r"unknown verifier 'veritass'; registered: counterfactual, first_sample"):
        load_config(path, ["verifier.name=veritass"])


def test_bad_override_names_the_override(tmp_path):
    path = write(tmp_path, "name: x\n")
    with pytest.raises(ConfigError, match=r"--set steer\.nn=8: unknown key 'steer\.nn'"):
        load_config(path, ["steer.nn=8"])
    with pytest.raises(ConfigError, match=r"--set steer\.n=many: steer\.n:"):
        load_config(path, ["steer.n=many"])
    with pytest.raises(ConfigError, match=r"expected dotted\.key=value"):
        parse_override("steer.n")
    with pytest.raises(ConfigError, match=r"steer\.n is a value, not a section"):
        load_config(path, ["steer.n=3", "steer.n.x=1"])


def test_cross_field_rule_names_both_keys(tmp_path):
    path = write(tmp_path, "name: x\ngenerator:\n  chunk_length: 4\nsteer:\n  exec_horizon: 6\n")
    with pytest.raises(ConfigError, match=r"steer\.exec_horizon \(6\) cannot exceed generator\.chunk_length \(4\)"):
        load_config(path)


def test_a_frame_shift_for_a_policy_that_reads_no_frames_is_refused(tmp_path):
    path = write(tmp_path, "name: x\npretrain:\n  image_shift_px: 4\n")
    with pytest.raises(ConfigError, match=r"pretrain\.image_shift_px .*needs observation: pixels"):
        load_config(path)
    assert load_config(path, ["pretrain.observation=pixels"]).pretrain.image_shift_px == 4


def test_each_policy_kind_has_its_own_pretraining_section(tmp_path):
    """pretrain.policy picks the section: a setting of the other kind is refused, naming the key and its kind."""
    from veritas_core.config import DiffusionPretrainConfig, FlowPretrainConfig

    path = write(tmp_path, "name: x\n")
    assert isinstance(load_config(path).pretrain, FlowPretrainConfig)  # no policy named: veritas_flow, as before
    diffusion = load_config(path, ["pretrain.policy=diffusion", "pretrain.horizon=32"]).pretrain
    assert isinstance(diffusion, DiffusionPretrainConfig) and diffusion.horizon == 32
    assert not hasattr(diffusion, "hidden_dim") and not hasattr(load_config(path).pretrain, "horizon")
    refused = {
        ("pretrain.horizon=32",): r"--set pretrain\.horizon=32: 'pretrain\.horizon' is a setting of pretrain\.policy: "
        r"diffusion, not of this one \(allowed here: .*hidden_dim",
        ("pretrain.policy=diffusion", "pretrain.hidden_dim=8"): r"'pretrain\.hidden_dim' is a setting of "
        r"pretrain\.policy: veritas_flow",
        ("pretrain.policy=unet",): r"--set pretrain\.policy=unet: pretrain\.policy: must be one of: veritas_flow, "
        r"diffusion \(got 'unet'\)",
        ("pretrain.hidden_dimm=8",): r"unknown key 'pretrain\.hidden_dimm'; did you mean 'hidden_dim'\?",
        ("pretrain.policy=diffusion", "pretrain.observation=scene"): r"pretrain\.observation: scene needs "
        r"pretrain\.policy: veritas_flow",
    }  # fmt: skip
    for overrides, message in refused.items():
        with pytest.raises(ConfigError, match=message):
            load_config(path, list(overrides))
    # chunk_length is bounded by the horizon only where there is one: veritas_flow samples chunk_length itself
    assert load_config(path, ["generator.chunk_length=24"]).generator.chunk_length == 24
    with pytest.raises(ConfigError, match=r"generator\.chunk_length \(24\) cannot exceed pretrain\.horizon \(16\)"):
        load_config(path, ["pretrain.policy=diffusion", "generator.chunk_length=24"])


def test_the_pretraining_key_reads_the_record_it_read_before_the_kinds_split(tmp_path):
    """Keys (pretraining ids, config hashes, lineage records) read every kind's fields, the other kind's at its
    defaults: the flat record they were computed from before, so no shipped base or earlier run is re-keyed."""
    from veritas_core.config import pretrain_key_record

    flow = load_config(write(tmp_path, "name: x\n")).pretrain
    record = flow.key_record()
    assert record["policy"] == "veritas_flow" and record["hidden_dim"] == 512
    assert record["horizon"] == 16 and record["down_dims"] == [32, 64, 128]  # diffusion's defaults, fixed
    assert pretrain_key_record(flow.model_dump(mode="json")) == record
    diffusion = load_config(write(tmp_path, "name: x\n"), ["pretrain.policy=diffusion"]).pretrain
    assert diffusion.key_record() == record | {"policy": "diffusion"}


def test_openai_planner_needs_an_endpoint_and_never_a_key_in_the_file(tmp_path):
    with pytest.raises(ConfigError, match=r"planner\.base_url and planner\.model"):
        load_config(write(tmp_path, "name: x\nplanner:\n  kind: openai\n"))
    with pytest.raises(ConfigError, match=r"unknown key 'planner\.api_key'"):
        load_config(write(tmp_path, "name: x\nplanner:\n  api_key: sk-123\n"))


def test_config_hash_is_stable_and_content_sensitive(tmp_path):
    a = load_config(write(tmp_path, "name: x\nsteer:\n  n: 4\n", "a.yaml"))
    b = load_config(write(tmp_path, "steer: {n: 4}\nname: x\n", "b.yaml"))
    c = load_config(write(tmp_path, "name: x\nsteer:\n  n: 5\n", "c.yaml"))
    assert config_hash(a) == config_hash(b)
    assert config_hash(a) != config_hash(c)
    assert len(config_hash(a)) == 16
    elsewhere = load_config(write(tmp_path, "name: x\nsteer: {n: 4}\nruntime: {data_root: /elsewhere}\n", "d.yaml"))
    assert config_hash(elsewhere) == config_hash(a)  # where a run happens is not what it computes


def test_configs_are_frozen():
    config = ExperimentConfig(name="x")
    with pytest.raises(ValueError, match="frozen"):
        config.steer.n = 3  # type: ignore[misc]


def test_every_config_key_is_read_somewhere():
    """A key nothing reads is a knob that silently does nothing (a GPU device that never reaches the policy):
    every field of every section must appear as an attribute read (`x.field`) or a string key (`x["field"]`)
    in the code, or in one of config.py's public methods (its validators only check what others read)."""
    import ast

    from pydantic import BaseModel

    from veritas_core import config as config_module

    root = Path(__file__).resolve().parents[1]
    used: set[str] = set()
    config_file = root / "veritas_core" / "config.py"
    for folder in ("veritas_core", "flows", "tasks", "benchmarks"):
        for path in (root / folder).rglob("*.py"):
            tree = ast.parse(path.read_text())
            scopes = [tree] if path != config_file else [
                n for n in ast.walk(tree) if isinstance(n, ast.FunctionDef) and not n.name.startswith("_")]  # fmt: skip
            for node in (n for scope in scopes for n in ast.walk(scope)):
                if isinstance(node, ast.Attribute):
                    used.add(node.attr)
                elif isinstance(node, ast.Constant) and isinstance(node.value, str):
                    used.add(node.value)
    own = [c for c in vars(config_module).values() if isinstance(c, type) and c.__module__ == config_module.__name__]
    sections = [c for c in own if issubclass(c, BaseModel)]
    unread = sorted(f"{c.__name__}.{f}" for c in sections for f in c.model_fields if f not in used)
    assert not unread, f"config keys nothing reads (wire them or remove them): {unread}"


def test_a_profile_extends_its_base_and_states_only_what_differs(tmp_path):
    root = Path(__file__).resolve().parents[1] / "configs"
    vlm, quickstart = load_config(root / "vlm.yaml"), load_config(root / "quickstart.yaml")
    assert vlm.name == "vlm" and vlm.description != quickstart.description
    assert vlm.pretrain == quickstart.pretrain and vlm.finetune == quickstart.finetune  # inherited: one shipped base
    assert vlm.planner.kind == "openai" and vlm.verifier.params == {"preset": "informative"}
    assert vlm.verifier.alpha == quickstart.verifier.alpha  # a section merges key by key
    (tmp_path / "a.yaml").write_text("extends: b.yaml\n")
    (tmp_path / "b.yaml").write_text("extends: a.yaml\n")
    with pytest.raises(ConfigError, match="a cycle"):
        load_config(tmp_path / "a.yaml")
    (tmp_path / "c.yaml").write_text("extends: missing.yaml\n")
    with pytest.raises(ConfigError, match=r"config file not found: .*missing\.yaml"):
        load_config(tmp_path / "c.yaml")


def test_a_planner_the_verifier_never_asks_is_warned_about(tmp_path):
    from typer.testing import CliRunner

    from flows.cli import app
    from veritas_core.config import config_warnings

    (tmp_path / "e.yaml").write_text(
        "verifier: {name: random}\nplanner: {kind: openai, base_url: 'http://127.0.0.1:9/v1', model: m}\n"
    )
    assert "never asks for a plan: no openai request is made" in config_warnings(load_config(tmp_path / "e.yaml"))[0]
    assert config_warnings(load_config(tmp_path / "e.yaml", ["verifier.name=veritas"])) == []
    shown = CliRunner().invoke(app, ["config", "show", "-c", str(tmp_path / "e.yaml")])
    assert shown.exit_code == 0 and "warning: " in shown.output and "never asks for a plan" in shown.output


def test_no_profile_repeats_what_its_base_profile_holds():
    """A profile that extends another states only what differs: every value it writes differs from its base's."""
    import yaml

    from veritas_core.config import _read_profile

    configs = Path(__file__).resolve().parents[1] / "configs"
    extending = 0
    for path in sorted(configs.glob("*.yaml")):
        raw = yaml.safe_load(path.read_text())
        if "extends" not in raw:
            continue
        extending += 1
        base = _read_profile((path.parent / raw.pop("extends")).resolve())

        def repeated(mine, theirs, where=""):
            if isinstance(mine, dict) and isinstance(theirs, dict):
                return [r for k, v in mine.items() if k in theirs for r in repeated(v, theirs[k], f"{where}.{k}")]
            return [where.lstrip(".")] if mine == theirs else []

        same = [k for k in repeated(raw, base) if k not in ("name", "description")]
        assert not same, f"{path.name} repeats its base's {same}"
    assert extending >= 3  # generalist on paper, pixels on generalist, vlm on quickstart


def test_a_policy_trained_elsewhere_is_checked_against_the_suite_when_the_config_loads(tmp_path):
    """From its config.json alone (no weights loaded): state and action layout, RGB cameras at sim.image_size,
    no input the suite lacks; each problem names the feature, and a checkpoint made later in the run is left to
    the load-time check."""
    import json

    from veritas_core.config import ConfigError, load_config

    def checkpoint(name: str, inputs: dict, action=(7,)) -> str:
        folder = tmp_path / name
        folder.mkdir()
        features = {k: {"type": "VISUAL" if "images" in k else "STATE", "shape": list(v)} for k, v in inputs.items()}
        outputs = {"action": {"type": "ACTION", "shape": list(action)}}
        declared = {"type": "act", "input_features": features, "output_features": outputs}
        (folder / "config.json").write_text(json.dumps(declared))
        return f"generator.checkpoint={folder}"

    fits = checkpoint("fits", {"observation.state": (7,), "observation.images.top": (3, 128, 128)})
    assert load_config("configs/quickstart.yaml", ["generator.kind=lerobot", fits]).generator.kind == "lerobot"
    small = checkpoint("small", {"observation.state": (7,), "observation.images.top": (3, 96, 96)})
    with pytest.raises(
        ConfigError,
        match=r"observation\.images\.top has shape \(3, 96, 96\); the suite gives "
        r"\(3, 128, 128\): set generator\.features\.image_size: 96",
    ):
        load_config("configs/quickstart.yaml", ["generator.kind=lerobot", small])
    resized = load_config("configs/quickstart.yaml",
                          ["generator.kind=lerobot", small, "generator.features.image_size=96"])  # fmt: skip
    # the policy's frames at 96, the verifier's camera still at 128
    assert resized.sim.image_size == 128 and resized.generator.features.layout().image_size == 96
    assert load_config("configs/quickstart.yaml", ["generator.kind=lerobot", small, "sim.image_size=96"])
    other = checkpoint("other", {"observation.state": (8,), "observation.images.wrist": (1, 128, 128),
                                 "observation.depth": (1,)}, action=(14,))  # fmt: skip
    with pytest.raises(ConfigError) as error:
        load_config("configs/quickstart.yaml", ["generator.kind=lerobot", other])
    message = str(error.value)
    assert "observation.state has shape (8,); this suite's state is (7,): set generator.features.state" in message
    assert "observation.images.wrist has shape (1, 128, 128); the suite's camera gives RGB frames" in message
    assert "inputs this suite does not provide: observation.depth" in message
    assert "action has shape (14,); this suite's robot takes (7,)" in message
    # generator.features: the state components it reads and its action order, checked against what it declares
    four = checkpoint("four", {"observation.state": (4,), "observation.images.top": (3, 128, 128)})
    reads = "generator.features.state=[x, y, z, gripper_opening]"
    mapped = load_config("configs/quickstart.yaml", ["generator.kind=lerobot", four, reads])
    assert mapped.generator.features.state == ("x", "y", "z", "gripper_opening")
    with pytest.raises(ConfigError, match=r"observation\.state has shape \(4,\); this suite's state is \(7,\)"):
        load_config("configs/quickstart.yaml", ["generator.kind=lerobot", four])
    with pytest.raises(ConfigError, match=r"generator\.features: .*the action must name each of dx, .* once"):
        load_config("configs/quickstart.yaml",
                    ["generator.kind=lerobot", fits, "generator.features.action=[dx, dy]"])  # fmt: skip
    with pytest.raises(ConfigError, match=r"generator\.features\.state\.1: Input should be 'x', 'y'"):
        load_config("configs/quickstart.yaml", ["generator.kind=lerobot", fits, "generator.features.state=[x, q]"])
    with pytest.raises(ConfigError, match=r"generator\.features maps a LeRobot policy trained elsewhere"):
        load_config("configs/quickstart.yaml", ["generator.features.image_size=96"])
    later = f"generator.checkpoint={tmp_path / 'made-by-the-run'}"
    assert load_config("configs/quickstart.yaml", ["generator.kind=lerobot", later]).generator.checkpoint
