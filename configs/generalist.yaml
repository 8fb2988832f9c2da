# A first generalist profile (issue 17): the embedded policy pretrained on a Bridge-like corpus instead of on the
# evaluation tasks. 17 pick-and-place pairs over the scene's objects (veritas_core/envs/tabletop/corpus.py), 20
# demonstrations each from operators of varied styles and phrasings; the four SimplerEnv tasks appear rarely
# (3 demonstrations each). The policy sees every object's slot and the instruction's words, and must learn which
# object the instruction means (pretrain.observation: scene). Evaluation is the paper profile's.
name: generalist
description: Generalist base policy (Bridge-like corpus, SimplerEnv tasks rare), paper-scale evaluation.
seed: 0
pretrain:
  observation: scene
  corpus:
    pairs: all
    demos_per_pair: 20
    evaluation_tasks: rare
    rare_demos: 3
  demo_noise: 0.5
  train_steps: 9000
  batch_size: 32
steer:
  n: 8
  exec_horizon: 4
rollout:
  episodes_per_task: 50
finetune:
  steps: 2000
  batch_size: 32
  lr: 5.0e-5
  mix_pretrain_fraction: 0.5
evaluate:
  episodes_per_task: 50
flywheel:
  rounds: 3
experiments:
  verifiers: [base, veritas, oracle_lookahead]
