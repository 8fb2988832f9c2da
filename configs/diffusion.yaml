# LeRobot's own diffusion policy as the generator (issue 29): a policy class this project did not write, pretrained
# by lerobot-train on the camera frames of one task's scripted demonstrations. It has no language input, so it is
# one policy per task (the instruction's word ids still ride in observation.environment_state, constant here, with
# the hand's pixel through the camera's calibration). Its ResNet-18 is trained from scratch (no hub weights), with
# group norm, on the frame resized to 96 and cropped to 88 (at random in training, in the centre at inference).
# The training budget is what 2 cores allow; the base rate it gives is reported as base_success.diffusion.
name: diffusion
description: LeRobot diffusion policy (camera + proprioception, ResNet-18 from scratch), one task, paper-scale evaluation.
seed: 0
sim:
  tasks: [eggplant_in_basket]
pretrain:
  policy: diffusion
  observation: pixels
  demos_per_task: 100
  demo_noise: 0.5
  train_steps: 4000
  batch_size: 16
  lr: 1.0e-4
  down_dims: [32, 64, 128]
  horizon: 16
  inference_steps: 10
generator:
  chunk_length: 8
steer:
  n: 8
  exec_horizon: 4
rollout:
  episodes_per_task: 50
finetune:
  steps: 1000
  batch_size: 16
  lr: 5.0e-5
  mix_pretrain_fraction: 0.5
evaluate:
  episodes_per_task: 50
flywheel:
  rounds: 1
  # PNG frames, not video: a random read costs 2.3 ms against 9.8 ms from MP4 (results/bench/export.json), a
  # tenth of this policy's 20 ms per sample update against a half
  export_images: image
experiments:
  verifiers: [base, veritas, oracle_lookahead]
