# The larger pixel learner (configs/pixels-large.yaml) in the generalist's lineage form: each round fine-tunes
# the base on every round's verified successes so far, at lr 3e-4 for max(2000, 20 x successes) steps and pulled
# halfway back (recipe `strong-interpolated`), where pixels-large fine-tunes round k-1's policy on round k's
# successes at the paper's 5e-5. The question it is for: that form held the larger generalist's rounds 2 and 3
# (-1 and -0.5 against their parents), and pixels-large's second fine-tune lost 6.5 points in the paper's form.
# Round 1 collects with the same base on the same layouts as pixels-large's round 1 (Cached), so the two round-1
# fine-tunes are paired on one collection. The gate (validation on fresh collection layouts) stays on.
extends: pixels-large.yaml
name: pixels-large-frombase
description: Larger pixel generalist lineage, the base fine-tuned on every round's successes (generalist form).
finetune:
  lr: 3.0e-4
  interpolate: 0.5
  steps_per_episode: 20
flywheel:
  finetune_from: base
  d_auto: cumulative
