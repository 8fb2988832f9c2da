"""Experiment configuration: one YAML file describes one experiment completely.

Every section is a frozen pydantic model that rejects unknown keys, so a typo fails at load time with the file and
the dotted key in the message instead of being silently ignored. Defaults are the paper's where it states one
(N = 5 samples, fine-tuning lr 5e-5); the YAML file overrides them and `--set a.b=value` overrides the file.

Sections are consumed by the component that owns them; `veritas config show` prints the resolved experiment and
its content hash, which later steps use as part of their cache keys.
"""

from __future__ import annotations

import difflib
import functools
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Annotated, Any, Literal, get_args

import yaml
from pydantic import BaseModel, ConfigDict, Discriminator, Field, Tag, ValidationError, field_validator, model_validator

from veritas_core.dataset_format import ACTION_NAMES, STATE_NAMES, PolicyLayout, feature_problems
from veritas_core.hashing import content_hash
from veritas_core.steering.condition import Condition
from veritas_core.training.recipes import RECIPES

TaskName = Literal["spoon_on_towel", "carrot_on_plate", "stack_cube", "eggplant_in_basket"]
ALL_TASKS: tuple[TaskName, ...] = ("spoon_on_towel", "carrot_on_plate", "stack_cube", "eggplant_in_basket")


class ConfigError(ValueError):
    """A config that cannot be used. The message names the file and the dotted key."""


class Section(BaseModel):
    # allow_inf_nan: YAML spells .inf and .nan, and a bound like gt=0 alone lets infinity through
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


class SimConfig(Section):
    """The embedded MuJoCo tabletop suite (SimplerEnv's four Bridge tasks)."""

    tasks: tuple[TaskName, ...] = ALL_TASKS
    image_size: int = Field(128, ge=32, le=1024, description="square RGB side in pixels, verifier camera")


class CorpusConfig(Section):
    """A Bridge-like pretraining corpus (veritas_core/envs/tabletop/corpus.py): which pick-and-place pairs of the
    scene's objects, how many demonstrations each, and how the SimplerEnv evaluation tasks appear in it."""

    pairs: Literal["all"] | tuple[str, ...] = Field("all", description="corpus pair names, or all 17")
    demos_per_pair: int = Field(20, ge=1)
    evaluation_tasks: Literal["held_out", "rare", "full"] = Field(
        "rare", description="held_out: none of their demos; rare: rare_demos each; full: demos_per_pair each"
    )
    rare_demos: int = Field(3, ge=1, description="demonstrations of each evaluation task when evaluation_tasks: rare")
    styles: bool = Field(True, description="a different operator strategy per demonstration (ExpertStyle)")
    phrasings: bool = Field(True, description="a different phrasing of the instruction per demonstration")

    @model_validator(mode="after")
    def _known_pairs(self) -> CorpusConfig:
        from veritas_core.envs.tabletop.corpus import CORPUS  # lazily: a config loads without the simulator

        unknown = [] if self.pairs == "all" else [p for p in self.pairs if p not in CORPUS]
        if unknown:
            raise ValueError(f"unknown corpus pairs {unknown}; known: {', '.join(CORPUS)}")
        if not self.pairs:  # found by the config fuzzer: an empty corpus passed and pretrained on nothing
            raise ValueError("pairs is empty: name at least one corpus pair, or all")
        return self

    def demo_counts(self, evaluation: Iterable[str]) -> dict[str, int]:
        """Demonstrations per task: every selected pair, the evaluation tasks as `evaluation_tasks` says."""
        from veritas_core.envs.tabletop.corpus import CORPUS  # lazily: a config loads without the simulator

        evaluation = set(evaluation)
        per_eval = {"held_out": 0, "rare": self.rare_demos, "full": self.demos_per_pair}[self.evaluation_tasks]
        names = list(CORPUS) if self.pairs == "all" else list(self.pairs)
        counts = {n: per_eval if n in evaluation else self.demos_per_pair for n in names}
        return {n: c for n, c in counts.items() if c > 0}


class _PretrainCommon(Section):
    """Scripted-expert demonstrations -> LeRobot dataset -> lerobot-train. The honest quality knobs live here:
    the number of demonstrations, the demonstration noise and the training steps. Each policy kind adds its own
    model's settings (FlowPretrainConfig, DiffusionPretrainConfig); `pretrain.policy` picks which."""

    demos_per_task: int = Field(100, ge=1)
    demo_noise: float = Field(0.5, ge=0, description="scale of the expert's action noise and approach variation")
    demo_seed: int = Field(0, ge=0, description="first random-layout seed for demonstrations")
    observation: Literal["grounded", "scene", "pixels"] = Field(
        "grounded",
        description="grounded: the two objects the instruction names (a lexicon); scene: every object's "
        "slot and the instruction's words, grounding learned (veritas_flow only); pixels: the camera frame and the "
        "instruction's words, no detector (LeRobot's diffusion reads the frame with its own ResNet)",
    )
    corpus: CorpusConfig | None = Field(
        None, description="a Bridge-like multi-task corpus (the generalist); none: demos_per_task of each sim.tasks"
    )
    # lerobot-train's per-sample reads (about 2 ms each here), not the model update, set the pace: steps x
    # batch_size samples are read; veritas_flow draws flow_draws_per_sample (noise, time) pairs per sample read.
    train_steps: int = Field(9000, ge=1)
    batch_size: int = Field(32, ge=1)
    lr: float = Field(1e-3, gt=0)
    inference_steps: int = Field(10, ge=1, description="sampler steps (DDIM for diffusion, Euler for veritas_flow)")

    def key_record(self) -> dict:
        """What a pretraining (and a config hash) is keyed on: see pretrain_key_record."""
        return pretrain_key_record(self.model_dump(mode="json"))


class FlowPretrainConfig(_PretrainCommon):
    """veritas_flow: the flow-matching MLP written to LeRobot's PreTrainedPolicy interface (a LeRobot plugin)."""

    policy: Literal["veritas_flow"] = Field(
        "veritas_flow", description="veritas_flow (flow-matching MLP, a LeRobot plugin) or LeRobot's diffusion U-Net"
    )
    hidden_dim: int = Field(512, ge=8, description="veritas_flow MLP width: 3 layers of 512 are about 0.6 M params")
    num_layers: int = Field(3, ge=1)
    flow_draws_per_sample: int = Field(16, ge=1, description="flow-matching draws per loaded sample (free here)")
    image_shift_px: int = Field(
        0,
        ge=0,
        le=16,
        description="veritas_flow with pixels: training frames translated by up to this many pixels "
        "(the hand's pixel and grounding labels with them); 0 = none",
    )

    @model_validator(mode="after")
    def _shift_needs_pixels(self) -> FlowPretrainConfig:
        if self.image_shift_px and self.observation != "pixels":
            raise ValueError("pretrain.image_shift_px shifts veritas_flow's camera frames: it needs observation: "
                             "pixels (diffusion's is image_crop_ratio)")  # fmt: skip
        return self


class DiffusionPretrainConfig(_PretrainCommon):
    """LeRobot's own diffusion U-Net; reading the camera (observation: pixels), its ResNet-18 from scratch."""

    policy: Literal["diffusion"] = "diffusion"
    down_dims: tuple[int, ...] = Field((32, 64, 128), min_length=1, description="U-Net widths: about 1.2 M params")
    horizon: int = Field(16, ge=2, description="actions the diffusion model predicts; the first chunk_length run")
    # Its cost is set by the side it sees (0.64 s per step of 32 at 88 px, 0.98 s at 112 px, one thread here), so
    # the frame is resized, then cropped at random in training (a shift augmentation) and in the centre at inference.
    image_resize: int = Field(96, ge=16, description="diffusion with frames: the side the frame is resized to")
    image_crop_ratio: float = Field(0.92, gt=0, le=1, description="diffusion with frames: crop side / resized side")

    @model_validator(mode="after")
    def _scene_needs_veritas_flow(self) -> DiffusionPretrainConfig:
        if self.observation == "scene":
            raise ValueError("pretrain.observation: scene needs pretrain.policy: veritas_flow (its learned "
                             "grounding over object slots)")  # fmt: skip
        return self

    @model_validator(mode="after")
    def _horizon_fits_unet(self) -> DiffusionPretrainConfig:
        factor = 2 ** len(self.down_dims)
        if self.horizon % factor:
            raise ValueError(
                f"pretrain.horizon ({self.horizon}) must be a multiple of 2**len(pretrain.down_dims) = {factor}"
            )
        return self


PRETRAIN_KINDS: dict[str, type[_PretrainCommon]] = {"veritas_flow": FlowPretrainConfig,
                                                    "diffusion": DiffusionPretrainConfig}  # fmt: skip


def _pretrain_kind(value: Any) -> str:
    """The section's kind: its `policy` key, veritas_flow when it names none (the default before the union)."""
    if isinstance(value, Mapping):
        return value.get("policy", "veritas_flow")
    return getattr(value, "policy", "veritas_flow")


def pretrain_key_record(section: Mapping) -> dict:
    """A pretraining section (dumped) as its keys read it: every kind's fields, the other kinds' at their defaults.
    It is the flat record the keys were computed from before each kind had its own section, so the shipped bases
    (quickstart, pixels, generalist) and every run built on them keep their ids; the other kinds' fields never
    reach training, so their fixed defaults key nothing that differs."""
    record: dict = {}
    for kind in PRETRAIN_KINDS.values():
        record |= kind.model_construct().model_dump(mode="json")
    return record | dict(section)


# Settings added after keys were first recorded, keyed only when set away from their default: a release that adds
# one re-keys no config hash, lineage or cached step that leaves it as it is.
# evaluate.frames decides no step but the evaluation batches, which carry it in their own ids (rollout_key).
KEYED_WHEN_SET = (("generator", "features"), ("finetune", "validation_episodes_per_task"), ("finetune", "interpolate"),
                  ("finetune", "ema_decay"), ("evaluate", "frames"), ("flywheel", "finetune_from"),
                  ("finetune", "steps_per_episode"))  # fmt: skip


@functools.cache
def _defaults() -> dict:
    return ExperimentConfig.model_validate({"name": "defaults"}).model_dump(mode="json")


def config_key_record(dumped: Mapping) -> dict:
    """A dumped experiment config as keys read it (config_hash, a lineage's record, the Prefect tasks' keys)."""
    out = dict(dumped)
    if isinstance(out.get("pretrain"), Mapping):
        out["pretrain"] = pretrain_key_record(out["pretrain"])
    for section, key in KEYED_WHEN_SET:
        values = out.get(section)
        if isinstance(values, Mapping) and key in values and values[key] == _defaults()[section][key]:
            out[section] = {k: v for k, v in values.items() if k != key}
    return out


# One section per policy kind, picked by `pretrain.policy`: a diffusion setting on a flow policy (or the reverse)
# is an unknown key at load time, not a field that silently does nothing.
PretrainConfig = Annotated[
    Annotated[FlowPretrainConfig, Tag("veritas_flow")] | Annotated[DiffusionPretrainConfig, Tag("diffusion")],
    Discriminator(
        _pretrain_kind,
        custom_error_type="pretrain_policy",
        custom_error_message=f"must be one of: {', '.join(PRETRAIN_KINDS)}",
    ),
]


StateName = Literal["x", "y", "z", "roll", "pitch", "yaw", "gripper_opening"]
ActionName = Literal["dx", "dy", "dz", "droll", "dpitch", "dyaw", "gripper"]


class PolicyFeaturesConfig(Section):
    """How a LeRobot policy trained elsewhere reads and drives the suite: its camera inputs get the suite's one
    camera, resized to image_size; its state is the named components in its order; its action the named components
    in its order. Checked against the checkpoint's config.json when the config loads, each mismatch named by its
    feature; D_auto is exported in the same layout, so its fine-tune trains on what it reads."""

    camera: Literal["front"] = Field("front", description="the suite camera every camera input of the policy gets")
    image_size: int | None = Field(
        None, ge=16, le=1024, description="the side the policy's frames are resized to; None: sim.image_size"
    )
    state: tuple[StateName, ...] = Field(STATE_NAMES, min_length=1, description="the state the policy reads, its order")
    action: tuple[ActionName, ...] = Field(ACTION_NAMES, description="the policy's action components, its order")

    @model_validator(mode="after")
    def _a_layout(self) -> PolicyFeaturesConfig:
        self.layout()  # its own checks: every action component once, no state component twice
        return self

    def layout(self) -> PolicyLayout:
        return PolicyLayout(self.image_size, self.state, self.action)


class GeneratorConfig(Section):
    """The policy sampled for N action chunks per decision."""

    kind: Literal["embedded", "lerobot"] = "embedded"
    checkpoint: Path | None = Field(None, description="a LeRobot pretrained_model folder; None = the embedded one")
    chunk_length: int = Field(8, ge=1, description="H, actions per sampled chunk")
    noise_scale: float = Field(1.0, gt=0, description="diversity knob: scale of the sampler's initial noise")
    device: str = "cpu"
    features: PolicyFeaturesConfig = PolicyFeaturesConfig()

    @model_validator(mode="after")
    def _lerobot_needs_checkpoint(self) -> GeneratorConfig:
        if self.kind == "lerobot" and self.checkpoint is None:
            raise ValueError("generator.kind 'lerobot' needs generator.checkpoint (a pretrained_model folder)")
        if self.kind == "embedded" and not self.features.layout().identity:
            raise ValueError("generator.features maps a LeRobot policy trained elsewhere (generator.kind: lerobot); "
                             "the embedded policy reads the suite as it records")  # fmt: skip
        return self


class PlannerConfig(Section):
    """Who draws the waypoint trace: the offline stand-in or an OpenAI-compatible VLM endpoint."""

    # offline: the stand-in for a VLM (the default); openai: a real VLM endpoint; oracle: PRIVILEGED, the scripted
    # expert's own path on the layout (a reference that measures what a perfect trace is worth; sim only)
    kind: Literal["offline", "openai", "oracle"] = "offline"
    base_url: str | None = None
    model: str | None = None
    # The key itself never lives in a config file: only the name of the variable that holds it.
    api_key_env: str = Field("VERITAS_VLM_API_KEY", pattern=r"^[A-Za-z_][A-Za-z0-9_]*$")
    timeout_s: float = Field(60.0, gt=0)
    max_retries: int = Field(3, ge=0, description="retries on 429, 5xx, timeouts and dropped connections")
    json_mode: bool = Field(True, description="ask for response_format json_object; dropped if the server refuses")
    extended_prompt: bool = Field(False, description="ask for gripper events and heights beyond the paper's schema")
    cache: bool = Field(True, description="reuse replies keyed by (model, prompt version, image hash, instruction)")

    @model_validator(mode="after")
    def _endpoint_complete(self) -> PlannerConfig:
        if self.kind == "openai" and (not self.base_url or not self.model):
            raise ValueError("planner.kind 'openai' needs planner.base_url and planner.model")
        return self


class VerifierConfig(Section):
    """Which verifier scores the candidates (by registry name) and its parameters."""

    name: str = "veritas"
    alpha: float = Field(0.5, ge=0, le=1, description="weight of progress i/K against proximity exp(-d/tau)")
    tau: float = Field(20.0, gt=0, description="proximity length scale, pixels")
    params: dict[str, float | int | str | bool] = Field(default_factory=dict)
    audit: bool = Field(False, description="sim only: log the privileged lookahead's potential of every "
                        "candidate beside the verifier's choice (which it leaves unchanged)")  # fmt: skip

    @model_validator(mode="after")
    def _known_verifier_and_parameters(self) -> VerifierConfig:
        """A misspelt verifier or parameter fails here, naming what exists, not at the first episode."""
        from veritas_core.verifiers.base import verifier_class  # lazily: registering them imports numpy only

        cls = verifier_class(self.name)  # ValueError listing the registered verifiers
        accepted = cls.parameter_names()
        if accepted is None:
            return self
        own = [name for name in accepted if name not in cls.config_params]
        unknown = sorted(set(self.params) - set(own))
        if unknown:
            raise ValueError(f"verifier {self.name!r} has no parameter {', '.join(map(repr, unknown))} (params: "
                             f"{', '.join(own) or 'none'}; alpha and tau are keys of their own)")  # fmt: skip
        return self


class SteerConfig(Section):
    """Best-of-N steering (Algorithm 1, Phase 1)."""

    n: int = Field(5, ge=1, le=1024, description="candidates per decision; the paper uses 5")
    exec_horizon: int = Field(4, ge=1, description="actions executed open-loop before resampling")


class RolloutConfig(Section):
    """Steered data collection: random layouts from `seed` (round r adds r * 10,000), apart from the
    demonstration seeds (from 0) and the evaluation seeds (from 1,000,000)."""

    episodes_per_task: int = Field(10, ge=1)
    workers: int = Field(2, ge=0, description="spawned rollout processes (0 = in this process)")
    episodes_per_job: int = Field(6, ge=1, description="episodes one worker runs per store commit")
    seed: int = Field(500_000, ge=0)


class FinetuneConfig(Section):
    """Behaviour cloning on D_auto (Algorithm 1, Phase 2)."""

    steps: int = Field(2000, ge=1)
    # A cumulative D_auto grows every round; a fixed step count then gives each verified success fewer passes
    # (the generalist's round 3, 305 successes: 2000 steps 0.39 unsteered, 6000 steps 0.45, paired +6 [+1, +11]).
    steps_per_episode: float = Field(
        0.0, ge=0, le=10_000, description="when > 0, the fine-tune takes max(steps, steps_per_episode x D_auto's "
        "verified successes) optimiser steps, so a larger D_auto gets as many passes; 0 = always `steps`",
    )  # fmt: skip
    lr: float = Field(5e-5, gt=0, description="the paper's fine-tuning learning rate")
    batch_size: int = Field(64, ge=1)
    mix_pretrain_fraction: float = Field(
        0.0, ge=0, lt=1, description="share of fine-tuning frames drawn from the pretraining data (0 = D_auto only)"
    )
    mix_dataset: Path | None = Field(
        None, description="LeRobot dataset to mix in; None = the demonstrations the embedded base was pretrained on"
    )
    device: str = Field(
        "auto", pattern=r"^(auto|cpu|mps|cuda(:\d+)?)$",
        description="lerobot-train's --policy.device: auto = cuda when torch sees a GPU, else cpu",
    )  # fmt: skip
    interpolate: float = Field(
        1.0, gt=0, le=1, description="the fine-tune's share of the round's weights, the rest those it started from "
        "(its parent's, or the base's under flywheel.finetune_from base: weight-space interpolation, after "
        "training); 1 = the fine-tune as trained",
    )  # fmt: skip
    ema_decay: float = Field(
        0.0, ge=0, lt=1, description="the round's weights are the exponential moving average of the fine-tune's "
        "over its optimiser steps, started at the parent's (which keeps a share ema_decay ** steps); 0 = the "
        "weights of the last step. The embedded veritas_flow policy only",
    )  # fmt: skip
    # Model selection on held-out collection layouts (the round's own seed range, never an evaluation or test
    # layout): the ratchet's guard, so a fine-tune that lost what its parent could do is not what the next round
    # collects with.
    validation_episodes_per_task: int = Field(
        0, ge=0, le=999, description="keep a round's fine-tune only when, unsteered, it succeeds at least as often as "
        "its parent on this many fresh collection layouts per task (else the round keeps its parent); 0 = keep it",
    )  # fmt: skip


class EvaluateConfig(Section):
    episodes_per_task: int = Field(24, ge=1)
    # Far from the collection seeds so that evaluation layouts never repeat training layouts.
    seed: int = Field(1_000_000, ge=0)
    split: Literal["dev", "test"] = Field(
        "dev",
        description="dev: the fixed layouts then random ones from `seed` (what verifiers were developed "
        "on); test: random layouts from 9,000,000 only, shared with no other split, for the final comparison",
    )
    frames: Literal["decisions", "every_step"] = Field(
        "decisions",
        description="the camera frames an evaluation (or validation) episode renders and stores: decisions = "
        "those the policy, planner and verifier read (every exec_horizon steps) and the last; every_step = all, for "
        "watching a whole episode in its MCAP file. The episodes are the same either way (rendering changes nothing "
        "in the simulator), and rendering is half of a step. "
        "Collection always keeps every frame (they are its dataset's)",
    )


class FlywheelConfig(Section):
    """Algorithm 1 repeated: each round collects with the previous round's checkpoint."""

    rounds: int = Field(1, ge=1, description="`veritas flywheel` runs until the lineage has this many rounds "
                        "(--until R and --add N say otherwise; a schedule adds one round a run)")  # fmt: skip
    lineage: str | None = Field(None, description="the lineage in the data root that runs continue (default: the "
                                "config's name); finished rounds are kept, never recomputed")  # fmt: skip
    d_auto: Literal["latest", "cumulative"] = Field(
        "latest", description="D_auto of round k: the verified successes of round k's collection (latest) or of "
        "every round's so far (cumulative). Measured on the pixel lineage's round 2 (one collection, dev): "
        "cumulative -4 [-9, +1] unsteered, +5 [-0.5, +10.5] steered (docs/experiments.md)"
    )  # fmt: skip
    # Fine-tuning each round from the base on every round's successes (with d_auto cumulative) rather than from the
    # parent: a round's policy is then one fine-tune away from the base, however many rounds ran, so what later
    # rounds change is the data, not how far the weights have walked.
    finetune_from: Literal["parent", "base"] = Field(
        "parent", description="the weights round k's fine-tune starts from (and finetune.interpolate pulls back "
        "toward): round k-1's checkpoint (parent, Algorithm 1) or the lineage's base (base; round k still collects "
        "with round k-1's checkpoint, and is compared with it)",
    )  # fmt: skip
    selection_rule: Literal["sim_success", "verifier_complete", "vlm_judge", "all"] = Field(
        "sim_success", description="which episodes become D_auto; all = unfiltered (a baseline)"
    )
    export_images: Literal["none", "image", "video"] = Field(
        "video",
        description="D_auto's copy with the camera frames, for the LeRobot policies that read a camera "
        "(ACT, diffusion, VLAs): video (AV1), image (PNG in the Parquet files) or none. The embedded policy, which "
        "reads no frames, fine-tunes on the frameless copy; a policy that reads the camera, on this one",
    )
    action_labels: Literal["executed", "denoised", "chosen"] = Field(
        "denoised",
        description="D_auto's actions: denoised (motion deltas averaged over 5 steps, jaw snapped open/closed, "
        "so the policy's sampling noise is not cloned; on the generalist, round 2: +12 points against -4 as "
        "executed), as executed, or chosen (each decision an episode of its own: the verifier's chosen chunk, "
        "whole, on the frames it ran from)",
    )
    evaluate_steered: bool = Field(True, description="also evaluate each checkpoint with steering")
    allow_privileged: bool = Field(False, description="let a privileged verifier or planner (oracle_lookahead, "
                                   "planner.kind oracle: simulator state) collect training data")  # fmt: skip
    report_overlays: int = Field(4, ge=0, description="trace-overlay images per round report")


class ExperimentsConfig(Section):
    """The paper's experiments (`veritas experiment run NAME`): the conditions each one compares. A condition is
    "base" (the plain policy), "steered" (the config's steering) or "VERIFIER[:k=v,...]" with n=N / h=H to
    override N and the execution horizon (e.g. "random", "veritas:depth_aware=true")."""

    verifiers: tuple[str, ...] = ("base", "veritas", "vlm_constraints", "heuristic", "random")
    n_values: tuple[int, ...] = Field((1, 2, 4, 8, 16, 32), description="the N sweep (paper: saturates past 8)")
    horizons: tuple[int, ...] = Field((1, 2, 4, 8), description="the execution-horizon sweep")
    calibration_bins: int = Field(5, ge=2)
    vgps: bool = Field(True, description="add the learned V-GPS-style baseline to the verifier comparison")
    vgps_steps: int = Field(3000, ge=1, description="IQL gradient steps")
    vgps_beta: float = Field(0.0, ge=0, description="0 = argmax Q; > 0 = sample from softmax(Q / beta)")
    foresight: bool = Field(True, description="add the learned foresight verifier to the verifier comparison, "
                            "trained on the plain policy's collection episodes")  # fmt: skip
    foresight_steps: int = Field(3000, ge=1, description="gradient steps of a learned verifier trained on the store "
                                 "(foresight; each member of the counterfactual ensemble)")  # fmt: skip
    foresight_audit: bool = Field(True, description="audit foresight's condition too (its rank agreement on its "
                                  "own decisions; the input ablations replay it on the student's)")  # fmt: skip
    counterfactual: bool = Field(False, description="add the counterfactual student (trained on the lookahead's "
                                 "potentials of audited plain-policy episodes on collection layouts: simulator "
                                 "labels) to the verifier comparison, once per rule in its rules")  # fmt: skip
    counterfactual_rules: tuple[Literal["argmax", "lcb", "worst", "conservative"], ...] = Field(
        ("conservative", "argmax"), min_length=1, description="the student's selection rules compared")  # fmt: skip
    counterfactual_ablations: tuple[Literal["foresight", "no_shape", "no_jaws"], ...] = Field(
        ("foresight", "no_shape", "no_jaws"), description="input sets the student is retrained without (foresight: "
        "no grasp group, foresight's inputs exactly; no_shape: no extents or axes; no_jaws: no object-in-jaws "
        "features), each replayed on the student's own audited decisions beside foresight: the audit's ablations",
    )  # fmt: skip
    audit: bool = Field(True, description="audit every steered condition of the verifier comparison against the "
                        "privileged lookahead (rank agreement, efficiency); sim only")  # fmt: skip
    robomonkey: bool = Field(True, description="add the RoboMonkey-style baseline to the verifier comparison")
    robomonkey_k: int = Field(16, ge=1, description="candidates drawn around the N samples")
    robomonkey_steps: int = Field(3000, ge=1, description="action-scorer gradient steps")
    data_sizes: tuple[int, ...] = Field((20, 30, 50, 100), description="trajectories per task, auto vs expert")
    finetune_recipes: tuple[str, ...] = Field(
        ("config", "strong", "strong-no-replay", "strong-all-choices"), min_length=1,
        description="the fine-tuning recipes `finetune-recipes` compares on round 1's collection "
        "(veritas_core/training/recipes.py; `veritas experiment recipes` lists them)",
    )  # fmt: skip
    scaling_collect_per_task: int | None = Field(
        None, ge=1, description="steered episodes per task collected for the auto data (None = rollout."
        "episodes_per_task); the largest K needs that many verified successes per task")  # fmt: skip

    @field_validator("verifiers")
    @classmethod
    def _conditions_parse(cls, values: tuple[str, ...]) -> tuple[str, ...]:
        for value in values:  # parsed where a person writes it: a malformed condition fails when the config loads
            Condition.parse(value)
        return values

    @model_validator(mode="after")
    def _known_recipes(self) -> ExperimentsConfig:
        unknown = [name for name in self.finetune_recipes if name not in RECIPES]
        if unknown:
            raise ValueError(f"experiments.finetune_recipes: no recipe {', '.join(map(repr, unknown))}; the "
                             f"recipes: {', '.join(RECIPES)}")  # fmt: skip
        return self


class RuntimeConfig(Section):
    """Where rollout batches run. process: Prefect threads each driving one spawned worker process
    (rollout.workers at a time); thread: in the flow's process (tests, debugging); dask: prefect-dask's
    DaskTaskRunner on the scheduler at dask_address (or a LocalCluster on 127.0.0.1 when None)."""

    task_runner: Literal["process", "thread", "dask"] = "process"
    dask_address: str | None = Field(None, description="tcp://host:port of a running Dask scheduler")
    torch_threads: int = Field(1, ge=1, description="1 is fastest on a small shared CPU box")
    data_root: Path | None = Field(None, description="None = $VERITAS_DATA_ROOT or the project's datasets/")


class ExperimentConfig(Section):
    name: str = Field(pattern=r"^[a-z0-9][a-z0-9_-]*$")
    description: str = ""
    seed: int = Field(0, ge=0)
    sim: SimConfig = SimConfig()
    pretrain: PretrainConfig = FlowPretrainConfig()
    generator: GeneratorConfig = GeneratorConfig()
    planner: PlannerConfig = PlannerConfig()
    verifier: VerifierConfig = VerifierConfig()
    steer: SteerConfig = SteerConfig()
    rollout: RolloutConfig = RolloutConfig()
    finetune: FinetuneConfig = FinetuneConfig()
    evaluate: EvaluateConfig = EvaluateConfig()
    flywheel: FlywheelConfig = FlywheelConfig()
    experiments: ExperimentsConfig = ExperimentsConfig()
    runtime: RuntimeConfig = RuntimeConfig()

    @property
    def data_root(self) -> Path:
        """Where this experiment's runs live: runtime.data_root, else $VERITAS_DATA_ROOT or the project's datasets/."""
        from veritas_core.runtime_env import data_root  # lazily: runtime_env reads the environment when asked

        return Path(self.runtime.data_root or data_root())

    def _checkpoint_feature_problems(self) -> list[str]:
        """A policy trained elsewhere is checked against the suite when the config loads, from its config.json:
        its state and action layout, its cameras (RGB at sim.image_size) and no input the suite lacks. (Loading
        it checks again, with its encoder's dimension.)"""
        if self.generator.kind != "lerobot" or self.generator.checkpoint is None:
            return []
        declared = _declared_features(self.generator.checkpoint)
        if declared is None:  # not there yet (made by a step of the run): checked when it loads
            return []
        inputs, action, images = declared
        layout = self.generator.features.layout()
        return feature_problems(inputs, action, state_dim=len(layout.state), action_dim=len(layout.action),
                                image_keys=images, image_size=layout.image_size or self.sim.image_size,
                                size_key="generator.features.image_size",
                                state_key="generator.features.state")  # fmt: skip

    @model_validator(mode="after")
    def _horizon_fits_chunk(self) -> ExperimentConfig:
        if isinstance(self.pretrain, DiffusionPretrainConfig) and self.generator.chunk_length > self.pretrain.horizon:
            raise ValueError(
                f"generator.chunk_length ({self.generator.chunk_length}) cannot exceed pretrain.horizon "
                f"({self.pretrain.horizon})"
            )
        if self.steer.exec_horizon > self.generator.chunk_length:
            raise ValueError(
                f"steer.exec_horizon ({self.steer.exec_horizon}) cannot exceed generator.chunk_length "
                f"({self.generator.chunk_length}): only sampled actions can be executed"
            )
        if problems := self._checkpoint_feature_problems():
            raise ValueError(f"generator.checkpoint {self.generator.checkpoint} was trained on other features: "
                             + "; ".join(problems))  # fmt: skip
        corpus = self.pretrain.corpus
        if corpus is not None and not corpus.demo_counts(self.sim.tasks):
            raise ValueError(
                "pretrain.corpus selects no demonstrations: its pairs are all evaluation tasks and "
                "evaluation_tasks is held_out"
            )
        return self


def _declared_features(checkpoint: Path) -> tuple[dict, tuple | None, tuple[str, ...]] | None:
    """A LeRobot checkpoint's input shapes, action shape and camera inputs, as its config.json declares them (read
    without loading the policy); None when there is no readable config.json there."""
    import json

    try:
        declared = json.loads((Path(checkpoint) / "config.json").read_text())
    except (OSError, ValueError):
        return None
    inputs = {k: tuple(v.get("shape") or ()) for k, v in (declared.get("input_features") or {}).items()}
    images = tuple(k for k, v in (declared.get("input_features") or {}).items() if v.get("type") == "VISUAL")
    action = (declared.get("output_features") or {}).get("action")
    return inputs, tuple(action.get("shape") or ()) if action else None, images


def config_hash(config: BaseModel) -> str:
    """Content hash of a resolved config (or one section): the same settings give the same id. An experiment's
    `runtime` section (where the data root is, which task runner, how many torch threads) says where and how a
    run happens, not what it computes, so the same experiment on another data root or cluster keeps its ids."""
    if isinstance(config, ExperimentConfig):
        return content_hash(config_key_record(config.model_dump(mode="json", exclude={"runtime"})))
    return content_hash(config.model_dump(mode="json"))


# --- loading -------------------------------------------------------------------------------------------------


class _UniqueKeyLoader(yaml.SafeLoader):
    """PyYAML keeps the last of two equal keys without a word; a config must not lose a setting that way."""


def _construct_unique_mapping(loader: _UniqueKeyLoader, node: yaml.MappingNode, deep: bool = False) -> dict:
    seen: set[Any] = set()
    for key_node, _ in node.value:
        key = loader.construct_object(key_node, deep=deep)
        if key in seen:
            raise yaml.constructor.ConstructorError(None, None, f"duplicate key {key!r}", key_node.start_mark)
        seen.add(key)
    return loader.construct_mapping(node, deep=deep)


_UniqueKeyLoader.add_constructor(yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG, _construct_unique_mapping)


def parse_override(text: str) -> tuple[tuple[str, ...], Any]:
    """`steer.n=8` -> (("steer", "n"), 8). The value is read as YAML, so numbers, booleans and lists work."""
    key, sep, raw = text.partition("=")
    path = tuple(part.strip() for part in key.split("."))
    if not sep or not all(path):
        raise ConfigError(f"--set {text!r}: expected dotted.key=value, for example --set steer.n=8")
    try:
        value = yaml.safe_load(raw) if raw.strip() else ""
    except yaml.YAMLError as exc:
        raise ConfigError(f"--set {text!r}: value is not valid YAML: {exc}") from exc
    return path, value


def _apply_override(raw: dict, path: tuple[str, ...], value: Any, text: str) -> None:
    node = raw
    for depth, part in enumerate(path[:-1]):
        child = node.setdefault(part, {})
        if not isinstance(child, dict):
            raise ConfigError(f"--set {text!r}: {'.'.join(path[: depth + 1])} is a value, not a section")
        node = child
    node[path[-1]] = value


def _tagged_members(annotation: Any) -> dict[str, type[BaseModel]]:
    """{tag: section} of a union picked by a tag (the pretraining kinds), else {}."""
    members = {}
    for arm in get_args(annotation):
        model, *metadata = get_args(arm) or (arm,)
        tag = next((m.tag for m in metadata if isinstance(m, Tag)), None)
        if tag is not None and isinstance(model, type) and issubclass(model, BaseModel):
            members[tag] = model
    return members


def _walk(loc: tuple) -> tuple[tuple, type[BaseModel] | None, dict[str, type[BaseModel]]]:
    """`loc` as a person writes it (a union's tag, which pydantic puts in the path, left out), the section it
    ends in (None past a non-section) and, where that section is one kind of a tagged union, all its kinds."""
    model: type[BaseModel] | None = ExperimentConfig
    kinds: dict[str, type[BaseModel]] = {}
    clean: list = []
    parts = list(loc)
    while parts:
        part = parts.pop(0)
        clean.append(part)
        field = model.model_fields.get(str(part)) if model is not None and isinstance(part, str) else None
        annotation = field.annotation if field else None
        sections = [a for a in get_args(annotation) if isinstance(a, type) and issubclass(a, BaseModel)]
        if len(sections) == 1 and type(None) in get_args(annotation):  # an optional section (pretrain.corpus)
            annotation = sections[0]
        kinds = _tagged_members(annotation)
        if kinds:  # pydantic's path names the kind next: step into it
            model = kinds[parts.pop(0)] if parts and parts[0] in kinds else None
        elif isinstance(annotation, type) and issubclass(annotation, BaseModel):
            model = annotation
        else:
            model, kinds = None, {}
    return tuple(clean), model, kinds


def _describe_errors(exc: ValidationError, source: str, overrides: Mapping[tuple[str, ...], str]) -> str:
    lines = []
    for error in exc.errors():
        loc, got = tuple(error["loc"]), error.get("input")
        if error["type"] == "pretrain_policy":  # the kind itself is wrong: say it of the key that names it
            loc, got = (*loc, "policy"), got.get("policy") if isinstance(got, Mapping) else got
        if error["type"] == "extra_forbidden":  # the unknown key itself is no field: walk to its section
            parent, section, kinds = _walk(loc[:-1])
            loc = (*parent, loc[-1])
        else:
            loc, section, kinds = _walk(loc)[0], None, {}
        key = ".".join(str(p) for p in loc) or "(top level)"
        origin = next((f"--set {t}" for p, t in overrides.items() if loc[: len(p)] == p), source)
        if error["type"] == "extra_forbidden":
            allowed = list(section.model_fields) if section else []
            owner = next((tag for tag, kind in kinds.items() if loc[-1] in kind.model_fields), None)
            if owner is not None:
                lines.append(f"{origin}: '{key}' is a setting of {'.'.join(map(str, loc[:-1]))}.policy: {owner}, "
                             f"not of this one (allowed here: {', '.join(allowed)})")  # fmt: skip
                continue
            hint = difflib.get_close_matches(str(loc[-1]), allowed, n=1)
            did_you_mean = f"; did you mean '{hint[0]}'?" if hint else ""
            lines.append(f"{origin}: unknown key '{key}'{did_you_mean} (allowed here: {', '.join(allowed)})")
        else:
            shown = f" (got {got!r})" if error["type"] != "missing" and not isinstance(got, Mapping) else ""
            message = error["msg"].removeprefix("Value error, ")
            lines.append(f"{origin}: {key}: {message}{shown}")
    return "invalid config:\n  " + "\n  ".join(lines)


def config_warnings(experiment: ExperimentConfig) -> list[str]:
    """Settings that are valid but do nothing as written, said where a person reads them (the CLI's stderr, the
    flywheel's log): a VLM endpoint configured for a verifier that never asks for a plan makes no request."""
    from veritas_core.verifiers.base import VERIFIER_REGISTRY, verifier_class  # lazily, as the check above

    out = []
    if experiment.planner.kind != "offline" and not verifier_class(experiment.verifier.name).needs_plan:
        asking = sorted(name for name, cls in VERIFIER_REGISTRY.items() if cls.needs_plan)
        out.append(f"planner.kind is {experiment.planner.kind!r} but verifier {experiment.verifier.name!r} never "
                   f"asks for a plan: no {experiment.planner.kind} request is made (verifiers that read a plan: "
                   f"{', '.join(asking)})")  # fmt: skip
    return out


def _merged(base: dict, over: dict) -> dict:
    """`over` on top of `base`, section by section (a mapping merges key by key; anything else replaces)."""
    out = dict(base)
    for key, value in over.items():
        out[key] = _merged(base[key], value) if isinstance(value, dict) and isinstance(base.get(key), dict) else value
    return out


def _read_profile(path: Path, seen: tuple[Path, ...] = ()) -> dict:
    """One file's mapping, on top of the profile its `extends:` names (relative to it): a profile states only what
    differs from its base. The name defaults to the file's own, never the base's."""
    if not path.is_file():
        siblings = sorted(p.name for p in path.parent.glob("*.yaml")) if path.parent.is_dir() else []
        known = f" (found here: {', '.join(siblings)})" if siblings else ""
        raise ConfigError(f"config file not found: {path}{known}")
    try:
        raw = yaml.load(path.read_text(), Loader=_UniqueKeyLoader)  # a SafeLoader subclass: no arbitrary objects
    except yaml.YAMLError as exc:
        raise ConfigError(f"{path}: not valid YAML: {exc}") from exc
    if raw is None:
        raw = {}
    if not isinstance(raw, dict):
        raise ConfigError(f"{path}: the top level must be a mapping of sections, got {type(raw).__name__}")
    parent = raw.pop("extends", None)
    if parent is None:
        return raw
    if not isinstance(parent, str):
        raise ConfigError(f"{path}: extends: the base profile's file name, got {parent!r}")
    base_path = (path.parent / parent).resolve()
    if base_path in seen:
        raise ConfigError(f"{path}: extends {parent}, which extends it again (a cycle)")
    base = _read_profile(base_path, (*seen, path.resolve()))
    for inherited in ("name", "description"):
        base.pop(inherited, None)
    return _merged(base, raw)


def load_config(path: str | Path, overrides: Iterable[str] = ()) -> ExperimentConfig:
    """Read, override and validate one experiment file (on top of the profile it `extends:`). Raises ConfigError
    naming the file and the key."""
    path = Path(path)
    raw = _read_profile(path)
    raw.setdefault("name", path.stem.replace(".", "-").lower())

    applied: dict[tuple[str, ...], str] = {}
    for text in overrides:
        key_path, value = parse_override(text)
        _apply_override(raw, key_path, value, text)
        applied[key_path] = text
    try:
        return ExperimentConfig.model_validate(raw)
    except ValidationError as exc:
        raise ConfigError(_describe_errors(exc, str(path), applied)) from None
