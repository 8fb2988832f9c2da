# A first generalist profile (issue 17): the embedded policy pretrained on a Bridge-like corpus instead of on the
# evaluation tasks. 17 pick-and-place pairs over the scene's objects (veritas_core/envs/tabletop/corpus.py), 20
# demonstrations each from operators of varied styles and phrasings; the four SimplerEnv tasks appear rarely
# (3 demonstrations each). The policy sees every object's slot and the instruction's words, and must learn which
# object the instruction means (pretrain.observation: scene). Evaluation, fine-tuning and rounds are the paper
# profile's; only what differs is written here.
extends: paper.yaml
name: generalist
description: Generalist base policy (Bridge-like corpus, SimplerEnv tasks rare), paper-scale evaluation.
pretrain:
  observation: scene
  corpus:
    pairs: all
    demos_per_pair: 20
    evaluation_tasks: rare
    rare_demos: 3
steer:
  n: 8
finetune:
  # the `strong-interpolated` recipe (veritas_core/training/recipes.py): lr 3e-4 for 2000 steps, then the weights
  # pulled halfway back to the parent's. On round 1's collection (the counterfactual student collecting, 85 verified
  # successes of 200), paired on 50 development layouts per task: +14 [+7, +21] over the base where the paper's
  # 5e-5 (recipe `paper-lr`, this profile's until 2026-12-24) was +3 [-5, +11]; +11.5 [+5, +18.5] over it, on the
  # random layouts as on the fixed ones (docs/experiments.md)
  lr: 3.0e-4
  interpolate: 0.5
  # a growing D_auto gets as many passes per verified success: max(2000, 20 x successes) steps (round 1's 85 keep
  # 2000; round 3's 309 take 6180). At round 3 of the base-started lineage, +6 [0, +12] over 2000 steps
  steps_per_episode: 20
flywheel:
  # Each round fine-tunes the base on every round's verified successes so far, rather than round k-1's policy on
  # round k's: round 2's successes alone taught the base 8 points less than round 1's (-8 [-14.5, -1.5]), both
  # together 5 more than round 2's alone, and the lineage started from the parent fell 7 and 2.5 points in rounds
  # 2 and 3. This way, rounds 2 and 3 are -1 and -0.5 against their parents and +8 [+1, +15] over that lineage's
  # round 3 (student collecting, 50 development layouts per task, paired; docs/experiments.md)
  finetune_from: base
  d_auto: cumulative
experiments:
  verifiers: [base, veritas, oracle_lookahead]
  # the auto data's collection is rollout.episodes_per_task per task (the paper profile's 250 were sized for the
  # specialist's stack_cube yield)
  scaling_collect_per_task: null
