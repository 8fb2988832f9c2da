# The camera-first generalist (issue 29): the generalist's corpus and evaluation, but the policy reads the camera
# frame itself (a small convolutional keypoint encoder trained from scratch, modulated by the instruction), its
# proprioception and the instruction's word ids: no detector, no object slots, no identities. Grounding comes from
# pixels, so a wrong-object reach is a failure it can make. Only what differs from the generalist is written here.
extends: generalist.yaml
name: pixels
description: Pixel generalist (camera frame + instruction words, no detector), Bridge-like corpus, paper-scale evaluation.
pretrain:
  observation: pixels
  corpus:
    # the knob that moves it (dev split, 200 episodes each): 20 per pair 0.02, 40 0.085, 80 0.135
    # (docs/findings.md); 80 takes about 37 min to pretrain alone here, past the 30 min aim, so the profile stays at 40
    demos_per_pair: 40
  # the convolutions, not the reads, set the pace here: fewer flow draws per frame read (the generalist's 16)
  flow_draws_per_sample: 8
rollout:
  # three times the generalist's collection: at this policy's yield (10 of 200 steered rollouts succeeded in a
  # first round of 50 per task) D_auto would hold ten episodes; collection is cheap here (about 25 s per 50).
  # Fine-tuning mixes half of each batch from the pretraining demonstrations, frames included, as the generalist's
  # (D_auto alone hurt).
  episodes_per_task: 150
finetune:
  # the paper's 5e-5 for 2000 steps, half of each batch replayed (recipe `paper-lr`), as the generalist's until
  # 2026-12-24: `strong-interpolated`, the generalist's now, was +6 [+1, +11] over it on the pixel lineage's round 1
  # on the development split and even with it on the test split (0 [-5, +5.5]); configs/pixels-showcase-interpolated.yaml
  # is the lineage that asks whether it holds later rounds
  lr: 5.0e-5
  interpolate: 1.0
  steps_per_episode: 0
flywheel:
  # the generalist's since 2026-12-24 (the base fine-tuned on every round's successes) is not measured here yet:
  # the pixel lineages ran and run Algorithm 1's form
  finetune_from: parent
  d_auto: latest
  # D_auto (and its pretraining mix) with the frames as PNG, not video: this policy's update is cheap, so reads
  # set the fine-tune's pace (one random read 2.3 ms from PNG against 9.8 ms from MP4: results/bench/export.json)
  export_images: image
