# The long lineage (issue 40): the camera-first generalist fine-tuned round after round on what its best
# verifier that reads no simulator state collects: VERITAS with every measured fix on (preset informative,
# +13.5 steered on the development split, where the paper form is +2; docs/findings.md). One run continues the
# lineage to flywheel.rounds; `--add 1` adds one. Only what differs from pixels.yaml is written here.
extends: pixels.yaml
name: pixels-showcase
description: Pixel generalist lineage, VERITAS (informative) collecting, as many rounds as it keeps improving.
verifier:
  params:
    preset: informative
finetune:
  # From round 4 on (2026-12-22): a round keeps its fine-tune only where, unsteered, it is at least at its parent's
  # level on 50 fresh collection layouts per task, else the lineage moves on with the parent. Round 3's fine-tune
  # lost 4.5 points to round 2's (development split); rounds 1-3 ran without it (their configs are in the
  # lineage's manifest), so continuing them needed --allow-config-change once.
  validation_episodes_per_task: 50
flywheel:
  rounds: 6
