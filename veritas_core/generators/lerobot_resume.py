"""`lerobot-train --resume=true`, made to end on the weights the run would have reached had it not been killed.

LeRobot's resume restores the weights, the optimiser, the scheduler, the RNG states and the sampler's place
(sample-exact), yet a resumed run still drifts: the training DataLoader's iterator, created afresh in the
resumed process, draws its worker base seed from torch's global generator. The uninterrupted run made that
draw once, at step 0 (persistent loader workers keep one iterator for the whole run), so the resumed run's
every later draw (the flow-matching noise and times of each training batch) is one place off, and its weights
differ. Here the first iterator created after the RNG states are restored draws from a copy of the generator
state, and the global state is put back as it was: the worker seeds only seed the loaders, whose samples use no
randomness (lerobot_train.TrainRun.num_workers), so nothing else changes. Runs without loader workers create an
iterator at every epoch; they are short (lerobot_train.LOADER_MIN_STEPS) and save no resumable checkpoint.

Run as `python -m veritas_core.generators.lerobot_resume <lerobot-train arguments>`.
"""

from __future__ import annotations

import sys


def _restored_state_survives_the_first_iterator() -> None:
    import torch
    from lerobot.scripts import lerobot_train
    from torch.utils.data import dataloader

    armed = [False]
    make_iterator = dataloader._BaseDataLoaderIter.__init__
    load_training_state = lerobot_train.load_training_state

    def load_then_arm(*args, **kwargs):
        loaded = load_training_state(*args, **kwargs)
        armed[0] = True
        return loaded

    def iterator_without_a_global_draw(self, loader, *args, **kwargs):
        if not armed[0]:
            return make_iterator(self, loader, *args, **kwargs)
        armed[0] = False
        state = torch.get_rng_state()
        try:
            return make_iterator(self, loader, *args, **kwargs)
        finally:
            torch.set_rng_state(state)

    lerobot_train.load_training_state = load_then_arm
    dataloader._BaseDataLoaderIter.__init__ = iterator_without_a_global_draw


def main() -> None:
    _restored_state_survives_the_first_iterator()
    from lerobot.scripts.lerobot_train import main as train

    sys.argv = ["lerobot-train", *sys.argv[1:]]
    train()


if __name__ == "__main__":
    main()
