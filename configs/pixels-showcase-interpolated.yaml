# The long lineage with the fine-tune that kept more on this profile's round 1: lr 3e-4 for 2000 steps, then its
# weights pulled halfway back to its parent's (the recipe `strong-interpolated`, the quickstart's). On round 1's
# collection (89 verified successes of 600), paired on 50 development layouts per task, it is +6 [+1, +11] over
# the pixels profile's recipe (lr 5e-5, no interpolation) and +16.5 over the base (2026-12-22, `veritas experiment
# run finetune-recipes -c configs/pixels-showcase.yaml --set name=pixels-showcase-recipes --set
# finetune.validation_episodes_per_task=0 --set 'experiments.finetune_recipes=[config,strong-interpolated]'`;
# docs/experiments.md). A lineage of its own: pixels-showcase's rounds ran under the other recipe.
extends: pixels-showcase.yaml
name: pixels-showcase-interpolated
description: Pixel generalist lineage as pixels-showcase, fine-tuned at lr 3e-4 and pulled halfway back to its parent.
finetune:
  lr: 3.0e-4
  interpolate: 0.5
