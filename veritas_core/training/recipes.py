"""Fine-tuning recipes as named things: what Phase 2 trains on and how hard, so that a round's recipe is a name a
person can list (`veritas experiment recipes`), compare (`veritas experiment run finetune-recipes`) and put in a
profile, not a row of --set strings.

A recipe is an overlay on a config: the `finetune` fields it sets and, where it changes what D_auto holds, the
flywheel fields that say so (selection rule, action labels). Everything else (the collection, the checkpoint it
starts from, the evaluation layouts) stays the round's, so recipes compared on one round are paired on the same
episodes.

Measured on the quickstart's round 1 (21 verified successes of 40 steered episodes; 50 development layouts per
task, paired on layout and sampling seed, 95% bootstrap; docs/experiments.md): `strong` against `paper` +7.5
[+2, +13.5]; against the base +1.5 [-6.5, +10]. Without replay, with failed episodes, or with the chosen chunks,
it loses 7 to 11 points to the base. `strong-interpolated` (its weights pulled halfway back to the parent's)
against `strong` +8.5 [+2, +15], against the base +10 [+3.5, +16.5]; on the test split, run once, 0 [-6, +6]
against the base where `strong` was -14 [-22, -6].
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any


@dataclass(frozen=True)
class FinetuneRecipe:
    name: str
    description: str
    finetune: dict[str, Any] = field(default_factory=dict)
    flywheel: dict[str, Any] = field(default_factory=dict)  # what D_auto holds: selection_rule, action_labels

    def apply(self, config: dict) -> dict:
        """`config` (a plain dict, as flows pass it) with this recipe's fields set."""
        return {**config, "finetune": {**config.get("finetune", {}), **self.finetune},
                "flywheel": {**config.get("flywheel", {}), **self.flywheel}}  # fmt: skip

    def settings(self) -> list[str]:
        """The fields it sets, as --set would write them."""
        return [f"{section}.{k}={v}" for section, fields in (("finetune", self.finetune), ("flywheel", self.flywheel))
                for k, v in fields.items()]  # fmt: skip


RECIPES: dict[str, FinetuneRecipe] = {}


def register(recipe: FinetuneRecipe) -> FinetuneRecipe:
    if recipe.name in RECIPES:
        raise ValueError(f"fine-tuning recipe {recipe.name!r} is already registered")
    RECIPES[recipe.name] = recipe
    return recipe


# The absolute recipes say they are not pulled back toward the parent (interpolate 1), so that a profile that
# interpolates (the quickstart) still compares them as they were measured.
STRONG = {"steps": 2000, "lr": 3e-4, "mix_pretrain_fraction": 0.5, "interpolate": 1.0}

register(FinetuneRecipe("config", "the config's own finetune section, unchanged"))
register(FinetuneRecipe("no-replay", "the config's, on D_auto alone (no pretraining replay)",
                        {"mix_pretrain_fraction": 0.0}))  # fmt: skip
register(FinetuneRecipe(
    "all-choices", "the config's, on every collected episode: the verifier's choice at every decision, failed "
    "episodes included (selection rule all)", flywheel={"selection_rule": "all"},
))  # fmt: skip
register(FinetuneRecipe(
    "paper", "the paper's learning rate (5e-5) for 500 steps, half of each batch from the pretraining data",
    {"steps": 500, "lr": 5e-5, "mix_pretrain_fraction": 0.5, "interpolate": 1.0},
))  # fmt: skip
register(FinetuneRecipe(
    "paper-lr", "the paper's learning rate (5e-5) for 2000 steps, half of each batch from the pretraining data: "
    "the generalist profile's recipe until 2026-12-24, the pixel profile's still",
    {"steps": 2000, "lr": 5e-5, "mix_pretrain_fraction": 0.5, "interpolate": 1.0},
))  # fmt: skip
register(FinetuneRecipe(
    "strong", "the pretraining's scale of update: lr 3e-4 for 2000 steps, half of each batch from the "
    "pretraining data (after a warmup of 200 and a cosine decay, 5e-5 x 500 steps hardly moves a policy "
    "pretrained at 1e-3)", STRONG,
))  # fmt: skip
register(FinetuneRecipe(
    "strong-interpolated", "as strong, then its weights pulled halfway back to its parent's (finetune.interpolate "
    "0.5, WiSE-FT): the quickstart's recipe", {**STRONG, "interpolate": 0.5},
))  # fmt: skip
register(FinetuneRecipe(
    "strong-ema", "as strong, its weights the moving average over the steps (finetune.ema_decay 0.999, started "
    "at the parent's, which keeps 13.5% after 2000 steps)", {**STRONG, "ema_decay": 0.999},
))  # fmt: skip
register(FinetuneRecipe("strong-no-replay", "as strong, on D_auto alone (no pretraining replay)",
                        {**STRONG, "mix_pretrain_fraction": 0.0}))  # fmt: skip
register(FinetuneRecipe(
    "strong-all-choices", "as strong, on every collected episode: the verifier's choice at every decision, failed "
    "episodes included (selection rule all)", STRONG, {"selection_rule": "all"},
))  # fmt: skip
register(FinetuneRecipe(
    "strong-chosen", "as strong, each decision of the verified successes an episode of its own: the chunk the "
    "verifier chose, whole, on the frames it ran from (action labels chosen)", STRONG, {"action_labels": "chosen"},
))  # fmt: skip


def recipe(name: str) -> FinetuneRecipe:
    try:
        return RECIPES[name]
    except KeyError:
        raise KeyError(f"no fine-tuning recipe {name!r}; the recipes: {', '.join(RECIPES)}") from None
