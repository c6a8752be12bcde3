"""Small real datasets (the arpctl writer, no images: nothing to decode) and tiny training options."""

from pathlib import Path

import numpy as np

from arpctl.data.episode import Episode
from arpctl.data.lerobot import write_dataset
from mw_fixtures import TINY

# a whole run in a second or two: both stages, one epoch of one step each, no alignment (no images)
QUICK = [*TINY, "--align-weight", "0", "--tokenizer-epochs", "1", "--policy-epochs", "1", "--steps-per-epoch", "1"]


def write_plain_dataset(root: Path, *, seed: int = 0, action_dim: int = 4, episodes: int = 3,
                        length: int = 24, force: bool = False) -> Path:
    """A dataset of random actions and states, written by arpctl's own writer."""
    rng = np.random.default_rng(seed)
    eps = [Episode(actions=rng.normal(size=(length, action_dim)).astype(np.float32),
                   states=rng.normal(size=(length, 3)).astype(np.float32), images={}, task="move")
           for _ in range(episodes)]
    write_dataset(eps, root, fps=10, robot_type="test", provenance={"source": "test"}, force=force)
    return root
