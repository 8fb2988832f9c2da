# Every experiment, tiny: what CI runs (tests/test_experiments.py). Numbers from it mean nothing; it proves the
# pipeline runs end to end. The pretraining section matches the test suite's tiny base, so CI trains it once.
name: smoke
description: Tiny profile of every experiment (2 tasks, 2 episodes per condition, a 4-step policy).
sim:
  tasks: [stack_cube, carrot_on_plate]
pretrain:
  demos_per_task: 2
  train_steps: 4
  batch_size: 8
  demo_noise: 0.3
  hidden_dim: 64
steer:
  n: 2
  exec_horizon: 4
rollout:
  episodes_per_task: 2
  episodes_per_job: 1
evaluate:
  episodes_per_task: 2
finetune:
  steps: 2
  batch_size: 4
  lr: 1.0e-3
flywheel:
  rounds: 2
  selection_rule: all    # a 4-step policy succeeds at nothing; `all` keeps the pipeline's every step running
  report_overlays: 1
experiments:
  verifiers: [base, veritas, "veritas:preset=informative", vlm_constraints, heuristic, random, oracle_lookahead]
  n_values: [1, 2, 4]
  horizons: [2, 4]
  vgps_steps: 100
  robomonkey_steps: 100
  foresight_steps: 50
  counterfactual: true
  robomonkey_k: 4
  data_sizes: [1, 2]
  scaling_collect_per_task: 3
runtime:
  task_runner: thread
