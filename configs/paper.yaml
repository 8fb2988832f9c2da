# The paper's scale on the embedded suite: >= 50 episodes per task and condition, three flywheel rounds.
name: paper
description: Paper-scale run on the embedded suite (hours on a CPU; use a Dask cluster or a GPU box).
seed: 0
pretrain:
  demos_per_task: 100
  train_steps: 20000
steer:
  n: 5                   # the paper's N; its simulation runs execute 4 of 8 actions
  exec_horizon: 4
rollout:
  episodes_per_task: 200
finetune:
  steps: 20000           # the paper trains 20k steps at lr 5e-5
  lr: 5.0e-5
evaluate:
  episodes_per_task: 60
flywheel:
  rounds: 3
