# The paper's scale on the embedded suite: >= 50 episodes per task and condition, three flywheel rounds.
# The base policy is the quickstart's (same pretraining section, so the same checkpoint is reused): the paper's
# generator (pi0) is pretrained elsewhere; what the paper fixes is the evaluation scale and the round count.
name: paper
description: Paper-scale run on the embedded suite (hours on 2 CPU cores; use a Dask cluster or a GPU box).
seed: 0
pretrain:
  demos_per_task: 100
  demo_noise: 0.5
  train_steps: 9000
  batch_size: 32
steer:
  n: 5                   # the paper's N; its simulation runs execute 4 of 8 actions
  exec_horizon: 4
rollout:
  episodes_per_task: 50
finetune:
  steps: 2000
  batch_size: 32
  lr: 5.0e-5             # the paper's fine-tuning learning rate
  mix_pretrain_fraction: 0.5
evaluate:
  episodes_per_task: 50  # >= 50 per task and condition
flywheel:
  rounds: 3
experiments:
  # veritas:preset=informative is the paper form with every measured fix on (veritas_core/verifiers/veritas.py);
  # veritas:planner=oracle and oracle_lookahead are PRIVILEGED references (simulator state): the trace and the
  # verifier at their best, to tell which link of the chain holds steering back. foresight, vgps and robomonkey
  # are added by the flags below (they are trained first).
  verifiers: [base, veritas, "veritas:preset=informative", "veritas:planner=oracle", vlm_constraints, heuristic,
              random, oracle_lookahead]
  n_values: [1, 2, 4, 8, 16, 32]
  horizons: [1, 2, 4, 8]
  data_sizes: [20, 30, 50, 100]   # trajectories per task; auto needs that many verified successes per task
  scaling_collect_per_task: 250   # steered episodes per task for the auto data (stack_cube succeeds ~1 in 4-5)
