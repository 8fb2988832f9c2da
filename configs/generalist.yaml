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
experiments:
  verifiers: [base, veritas, oracle_lookahead]
  # the auto data's collection is rollout.episodes_per_task per task (the paper profile's 250 were sized for the
  # specialist's stack_cube yield)
  scaling_collect_per_task: null
