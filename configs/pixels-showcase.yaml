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
flywheel:
  rounds: 6
