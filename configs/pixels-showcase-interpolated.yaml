# The long lineage with the fine-tune that kept more of this profile's round 1 on the development split: lr 3e-4
# for 2000 steps, then its weights pulled halfway back to its parent's (the recipe `strong-interpolated`, the
# quickstart's). On round 1's
# collection (89 verified successes of 600), paired on 50 development layouts per task, it is +6 [+1, +11] over
# the pixels profile's recipe (lr 5e-5, no interpolation) and +16.5 over the base (2026-12-22, `veritas experiment
# run finetune-recipes -c configs/pixels-showcase.yaml --set name=pixels-showcase-recipes --set
# finetune.validation_episodes_per_task=0 --set 'experiments.finetune_recipes=[config,strong-interpolated]'`;
# docs/experiments.md), most of it on the 24 fixed layouts per task (+8.3; random ones +3.8); on the test split,
# run once, the two are even (0 [-5, +5.5]). The question this lineage is for is the one round 1 cannot answer:
# whether the pull back toward the parent keeps later rounds from drifting as pixels-showcase's round 3 did.
# A lineage of its own: pixels-showcase's rounds ran under the other recipe.
extends: pixels-showcase.yaml
name: pixels-showcase-interpolated
description: Pixel generalist lineage as pixels-showcase, fine-tuned at lr 3e-4 and pulled halfway back to its parent.
finetune:
  lr: 3.0e-4
  interpolate: 0.5
