# The camera-first generalist's learner made larger, as configs/generalist-large.yaml did for the generalist: the
# same corpus, encoder, recipe and steps as configs/pixels-showcase.yaml, its velocity MLP four times the
# parameters (3 layers of 1024 against 512). The question it is for: on the generalist, the learner's size was the
# link that held the fine-tunes (+13 at base, and the same successes taught the larger policy 9 points more), and
# every pixel lineage so far stops near 0.2 after its second round (docs/experiments.md). Model size is an honest
# knob of the base policy. An experiment profile; the pixel profile's base is unchanged.
extends: pixels-showcase.yaml
name: pixels-large
description: Pixel generalist lineage as pixels-showcase, with a 4x larger velocity MLP (3 x 1024).
pretrain:
  hidden_dim: 1024
