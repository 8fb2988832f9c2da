# The long lineage with D_auto cumulative: round k fine-tunes on the verified successes of every round's
# collection so far instead of round k's alone (flywheel.d_auto). Round 1 is pixels-showcase's round 1 (the same
# steps, all Cached), and round 2 collects with the same round-1 checkpoint on the same layouts, so its fine-tune
# is paired with pixels-showcase's round 2 on one collection: the measured comparison behind the d_auto default.
# Evaluation renders every frame, as pixels-showcase's rounds 1-3 did, so the shared evaluations stay Cached.
extends: pixels-showcase.yaml
name: pixels-showcase-cumulative
description: Pixel generalist lineage as pixels-showcase, D_auto of every round so far.
evaluate:
  frames: every_step
flywheel:
  d_auto: cumulative
