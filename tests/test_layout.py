"""Architecture rules that are easy to break by accident."""

import ast
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_veritas_core_never_imports_prefect_in_source():
    offenders = []
    for path in (ROOT / "veritas_core").rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            names = []
            if isinstance(node, ast.Import):
                names = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module:
                names = [node.module]
            offenders += [
                f"{path.relative_to(ROOT)}: {n}" for n in names if n.split(".")[0] in {"prefect", "tasks", "flows"}
            ]
    assert not offenders


def _imports(path: Path) -> list[str]:
    names = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names += [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module:
            names.append(node.module)
    return names


# Lower layers never reach up: reading runs (analysis) never runs the pipeline, and neither the store nor an
# episode knows about the flywheel that schedules them.
NEVER_IMPORTS = {
    "analysis": ("veritas_core.pipeline", "veritas_core.training"),
    "data": ("veritas_core.pipeline", "veritas_core.analysis.report", "veritas_core.training"),
    "steering": ("veritas_core.pipeline", "veritas_core.training"),
    "envs": ("veritas_core.pipeline", "veritas_core.steering", "veritas_core.data"),
}


def test_imports_run_one_way_between_the_packages():
    offenders = [
        f"{path.relative_to(ROOT)} imports {name}"
        for package, banned in NEVER_IMPORTS.items()
        for path in (ROOT / "veritas_core" / package).rglob("*.py")
        for name in _imports(path)
        # whole module paths: veritas_core.data bans veritas_core.data.store, not veritas_core.dataset_format
        if any(name == b or name.startswith(b + ".") for b in banned)
    ]
    assert not offenders


# The library's layers, lowest first: a module may import its own layer and those below. Flat modules take the
# rank of what they define (shipped stores the checkpoints the generators train; doctor runs render_probe).
LAYERS = ("hashing", "atomic_io", "code_versions", "dataset_format", "runtime_env", "progress", "images", "config",
          "staging", "envs", "perception", "planning", "data", "generators", "shipped", "verifiers", "steering",
          "training", "analysis", "render_probe", "doctor", "pipeline")  # fmt: skip
# The imports that still climb, each with why (the issue that asked counted 14; analysis, training and verifiers
# no longer reach up into pipeline, analysis or each other):
CLIMBS = {
    # config is read by every layer and validates what a person writes against the registries they hold
    ("veritas_core/config.py", "veritas_core.envs.tabletop.corpus"): "corpus pairs named in pretrain.corpus",
    ("veritas_core/config.py", "veritas_core.steering.condition"): "conditions parsed where they are written",
    ("veritas_core/config.py", "veritas_core.training.recipes"): "recipes named in experiments.finetune_recipes",
    ("veritas_core/config.py", "veritas_core.verifiers.base"): "a verifier's parameters checked by its class",
    # D_auto's features are the policy's, computed by its encoder; the root check loads every checkpoint
    ("veritas_core/data/export.py", "veritas_core.generators.features"): "the encoder computes D_auto's features",
    ("veritas_core/data/root_check.py", "veritas_core.generators.lerobot_adapter"): "it loads every checkpoint",
    # pretraining reuses a shipped base when its id is current
    ("veritas_core/generators/pretrain.py", "veritas_core.shipped"): "a shipped base is reused, not retrained",
}


def test_the_library_imports_climb_only_where_listed():
    rank = {name: i for i, name in enumerate(LAYERS)}
    climbs = set()
    for path in (ROOT / "veritas_core").rglob("*.py"):
        parts = path.relative_to(ROOT / "veritas_core").with_suffix("").parts
        source = parts[0]
        for name in _imports(path):
            if name.startswith("veritas_core."):
                target = name.split(".")[1]
                assert source in rank and target in rank, f"{path}: {source} or {target} has no layer in LAYERS"
                if rank[target] > rank[source]:
                    climbs.add((str(path.relative_to(ROOT)), name))
    unexplained = climbs - set(CLIMBS)
    assert not unexplained, f"imports that climb to a higher layer: {sorted(unexplained)}"
    assert climbs == set(CLIMBS), f"listed but gone (remove them): {sorted(set(CLIMBS) - climbs)}"


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _runtime_imports(path: Path, modules: set[str]) -> set[str]:
    """The veritas_core modules `path` imports when it runs, lazily or not; imports under TYPE_CHECKING are not."""
    tree = ast.parse(path.read_text())
    typing_only = {id(sub) for node in ast.walk(tree)
                   if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test)
                   for sub in ast.walk(node)}  # fmt: skip
    found = set()
    for node in ast.walk(tree):
        if id(node) in typing_only:
            continue
        if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("veritas_core"):
            found |= {f"{node.module}.{a.name}" if f"{node.module}.{a.name}" in modules else node.module
                      for a in node.names}  # fmt: skip
        elif isinstance(node, ast.Import):
            found |= {a.name for a in node.names if a.name.startswith("veritas_core")}
    return found & modules


def test_no_two_modules_import_each_other():
    modules = {_module_name(p) for p in (ROOT / "veritas_core").rglob("*.py")}
    edges = {_module_name(p): _runtime_imports(p, modules) - {_module_name(p)}
             for p in (ROOT / "veritas_core").rglob("*.py")}  # fmt: skip
    loops = {tuple(sorted((a, b))) for a, targets in edges.items() for b in targets if a in edges.get(b, ())}
    assert not loops, sorted(loops)


def test_the_library_has_few_flat_modules_beside_its_packages():
    """The tree reads like the pipeline: the flat modules left are the shared utilities."""
    flat = {p.stem for p in (ROOT / "veritas_core").glob("*.py")} - {"__init__"}
    # code_versions and dataset_format are definitions every layer reads (the cached steps' versions, the datasets'
    # features), below all of them so that none climbs for them
    assert flat <= {"atomic_io", "code_versions", "config", "dataset_format", "doctor", "hashing", "images", "progress",
                    "render_probe", "runtime_env", "shipped", "staging"}  # fmt: skip


def test_importing_every_veritas_core_module_loads_no_prefect_and_lerobot_leaves_the_root_logger_alone():
    """One interpreter for both import checks (each costs a LeRobot-sized import): the library never imports
    Prefect; and a LeRobot import that logs would otherwise install Python's default root handler, and `make demo`
    printed every Prefect task log as `INFO:prefect.task_runs:...`."""
    modules = sorted(".".join(p.relative_to(ROOT).with_suffix("").parts) for p in (ROOT / "veritas_core").rglob("*.py"))
    code = (
        "from veritas_core.runtime_env import apply_project_env; apply_project_env()\n"
        "import importlib, logging, sys\n"
        f"for m in {modules!r}: importlib.import_module(m.removesuffix('.__init__'))\n"
        "print('prefect' in sys.modules)\n"
        "import lerobot.policies.factory\n"
        "print(sum(type(h) is logging.StreamHandler for h in logging.getLogger().handlers))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip().splitlines()[-2:] == ["False", "0"]


def test_datasets_folder_is_data_not_a_package_and_hf_datasets_wins():
    assert not (ROOT / "datasets" / "__init__.py").exists()
    assert (ROOT / "datasets" / "README.md").is_file()
    out = subprocess.run(
        [sys.executable, "-c", "import datasets; print(datasets.__file__); print(datasets.Dataset.__name__)"],
        capture_output=True,
        text=True,
        check=True,
        cwd=ROOT,
    )
    location, cls = out.stdout.split()
    assert "site-packages" in location and cls == "Dataset"


def test_project_env_keeps_tool_state_inside_the_project():
    for key in ("PREFECT_HOME", "HF_HOME", "HF_LEROBOT_HOME", "TORCH_HOME", "MPLCONFIGDIR"):
        assert Path(os.environ[key]).resolve().is_relative_to(ROOT), key
    assert os.environ["HF_HUB_OFFLINE"] == "1"
    assert os.environ["MUJOCO_GL"] in {"egl", "osmesa"}


def test_user_settings_win_over_project_defaults():
    from veritas_core.runtime_env import apply_project_env

    env = {"PREFECT_HOME": "/elsewhere"}
    applied = apply_project_env(env)
    assert env["PREFECT_HOME"] == "/elsewhere"
    assert "PREFECT_HOME" not in applied and "HF_HOME" in applied


def test_a_fresh_checkout_gets_its_prefect_home(tmp_path):
    """Prefect makes its home without parents; without .veritas/ its temporary server cannot open its DB."""
    state = tmp_path / "fresh" / ".veritas"
    script = "from veritas_core.runtime_env import apply_project_env; apply_project_env()"
    env = {k: v for k, v in os.environ.items() if k not in ("PREFECT_HOME", "VERITAS_STATE_DIR")}
    subprocess.run([sys.executable, "-c", script], env=env | {"VERITAS_STATE_DIR": str(state)}, check=True, cwd=ROOT)
    assert (state / "prefect").is_dir()


def test_python_version_is_pinned_for_pyenv_and_uv():
    assert (ROOT / ".python-version").read_text().strip() == "3.12.1"
    assert sys.version_info[:2] == (3, 12)
