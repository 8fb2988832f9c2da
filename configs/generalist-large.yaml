# The generalist's learner made larger: the same corpus, recipe and steps as configs/generalist.yaml, its MLP four
# times the parameters (3 layers of 1024, about 2.4 M, against 512 and 0.6 M). The question it is for: the
# generalist's fine-tunes stop at round 1's level and 400 expert demonstrations reach no higher
# (docs/experiments.md, "What holds the generalist at its parent's level"), which points at the learner's size or
# its update; model size is an honest knob of the base policy. An experiment profile, not the generalist's base;
# its base (pretrain-13fd3ca964576287) is shipped in checkpoints/, its demonstrations with the generalist's.
extends: generalist.yaml
name: generalist-large
description: Generalist base policy with a 4x larger MLP (3 x 1024), otherwise the generalist profile.
pretrain:
  hidden_dim: 1024
