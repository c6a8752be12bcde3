"""An Episode is plain arrays; the dataset writer never knows where it came from."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# Feature keys, as LeRobot names them.
ACTION = "action"
STATE = "observation.state"
IMAGE_PREFIX = "observation.images."


@dataclass
class Episode:
    actions: np.ndarray                      # (T, action_dim) float32
    states: np.ndarray                       # (T, state_dim) float32, proprioception
    images: dict[str, np.ndarray]            # camera name -> (T, height, width, 3) uint8, upright
    task: str                                # the task text (instruction or task name)
    success: bool | None = None
    action_names: list[str] | None = None
    state_names: list[str] | None = None
    source: str = ""                         # e.g. the file it came from, for provenance
    # True: the next Episode a source yields continues this one (a long recording comes in parts,
    # so no source holds an hour of frames at once); the writer joins the parts into one episode
    continued: bool = False

    def __post_init__(self) -> None:
        self.actions = np.asarray(self.actions, dtype=np.float32)
        self.states = np.asarray(self.states, dtype=np.float32)
        if self.actions.ndim != 2 or self.states.ndim != 2:
            raise ValueError("actions and states must be (T, dim) arrays")

    @property
    def length(self) -> int:
        return int(self.actions.shape[0])
