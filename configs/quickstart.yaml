# The embedded default, small but real: what `make demo` runs on a laptop CPU.
# Every key not written here takes the default documented in veritas_core/config.py (`veritas config show` prints all).
name: quickstart
description: Embedded MuJoCo suite, small pretrained policy, the counterfactual student steering (VERITAS one --set away), 1 flywheel round.
seed: 0
sim:
  image_size: 128
pretrain:
  policy: veritas_flow   # flow-matching MLP written to LeRobot's PreTrainedPolicy interface, trained by lerobot-train
  demos_per_task: 100
  demo_noise: 0.5
  train_steps: 9000
  batch_size: 32
generator:
  kind: embedded
  chunk_length: 8
planner:
  kind: offline          # stand-in for the VLM: colour detection + calibration, never the simulator's state
verifier:
  # The counterfactual student (veritas_core/verifiers/counterfactual.py): learned from the simulator's outcome of
  # every candidate on collection layouts, it reads camera detections, proprioception and actions only when it
  # scores. The round first runs the plain policy audited (its training data), then collects steered by it.
  # The paper's pixel-trace verifier is one --set away: --set verifier.name=veritas (alpha and tau are its keys).
  name: counterfactual
  alpha: 0.5
  tau: 20.0
steer:
  n: 5                   # the paper's N
  exec_horizon: 4
rollout:
  episodes_per_task: 10
finetune:
  # the `strong-interpolated` recipe (veritas_core/training/recipes.py): the paper's 5e-5 for 500 steps hardly
  # moves a policy pretrained at 1e-3 and lost 6 points on round 1; lr 3e-4 for 2000 steps is +7.5 [+2, +13.5]
  # over it, paired on 50 development layouts per task, but won on the fixed layouts and lost on random ones
  # (test split: -14 [-22, -6]); pulled halfway back to its parent's weights it is +8.5 [+2, +15] over that on
  # the development split and even with the base on the test split (docs/experiments.md)
  steps: 2000
  batch_size: 32
  lr: 3.0e-4
  mix_pretrain_fraction: 0.5   # half of the fine-tuning frames from the pretraining demos (D_auto alone: -11)
  interpolate: 0.5             # the round's weights: half the fine-tune's, half its parent's
evaluate:
  episodes_per_task: 24
flywheel:
  rounds: 1
  selection_rule: sim_success
experiments:
  foresight_steps: 1000  # gradient steps of the learned verifier the round trains (per ensemble member)
