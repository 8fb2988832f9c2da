"""Fine-tuning recipes as named things: what Phase 2 trains on and how hard, so that a round's recipe is a name a
person can list, compare (`veritas experiment run finetune-recipes`) and put in a profile, not a row of --set
strings.

A recipe is an overlay on a config: the `finetune` fields it sets and, where it changes what D_auto holds, the
flywheel's selection rule. Everything else (the collection, the checkpoint it starts from, the evaluation layouts)
stays the round's, so recipes compared on one round are paired on the same episodes.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any


@dataclass(frozen=True)
class FinetuneRecipe:
    name: str
    description: str
    finetune: dict[str, Any] = field(default_factory=dict)
    selection_rule: str | None = None  # flywheel.selection_rule; None keeps the config's

    def apply(self, config: dict) -> dict:
        """`config` (a plain dict, as flows pass it) with this recipe's fields set."""
        out = {**config, "finetune": {**config.get("finetune", {}), **self.finetune}}
        if self.selection_rule is not None:
            out["flywheel"] = {**config.get("flywheel", {}), "selection_rule": self.selection_rule}
        return out


RECIPES: dict[str, FinetuneRecipe] = {}


def register(recipe: FinetuneRecipe) -> FinetuneRecipe:
    RECIPES[recipe.name] = recipe
    return recipe


register(FinetuneRecipe("config", "the config's own finetune section, unchanged"))
register(FinetuneRecipe("no-replay", "the config's, on D_auto alone (no pretraining replay)",
                        {"mix_pretrain_fraction": 0.0}))  # fmt: skip
register(FinetuneRecipe(
    "all-choices", "the config's, on every collected episode: the verifier's choice at every decision, failed "
    "episodes included (selection rule all)", selection_rule="all",
))  # fmt: skip
register(FinetuneRecipe(
    "paper", "the paper's learning rate (5e-5) for 500 steps, half of each batch from the pretraining data",
    {"steps": 500, "lr": 5e-5, "mix_pretrain_fraction": 0.5},
))  # fmt: skip
register(FinetuneRecipe(
    "strong", "the pretraining's scale of update: lr 3e-4 for 2000 steps, half of each batch from the "
    "pretraining data (after a warmup of 200 and a cosine decay, 5e-5 x 500 steps hardly moves a policy "
    "pretrained at 1e-3)",
    {"steps": 2000, "lr": 3e-4, "mix_pretrain_fraction": 0.5},
))  # fmt: skip
register(FinetuneRecipe(
    "strong-no-replay", "as strong, on D_auto alone (no pretraining replay)",
    {"steps": 2000, "lr": 3e-4, "mix_pretrain_fraction": 0.0},
))  # fmt: skip
register(FinetuneRecipe(
    "strong-all-choices", "as strong, on every collected episode: the verifier's choice at every decision, failed "
    "episodes included (selection rule all)",
    {"steps": 2000, "lr": 3e-4, "mix_pretrain_fraction": 0.5}, selection_rule="all",
))  # fmt: skip


def recipe(name: str) -> FinetuneRecipe:
    try:
        return RECIPES[name]
    except KeyError:
        raise KeyError(f"no fine-tuning recipe {name!r}; the recipes: {', '.join(RECIPES)}") from None
