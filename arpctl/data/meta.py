"""What the networks need to know about a dataset; stored in each run's config.json."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np


@dataclass
class DatasetMeta:
    """What the networks need to know about the data; stored in the run's config.json."""

    action_dim: int
    state_dim: int
    cameras: list[str]
    image_shape: list[int]          # [height, width] of the first camera (see image_shapes)
    tasks: list[str]                # by task index
    fps: float
    action_low: list[float]
    action_high: list[float]
    state_mean: list[float]
    state_std: list[float]
    # camera -> [height, width]; runs written before cameras could differ in size have only
    # image_shape, which then holds for every camera
    image_shapes: dict[str, list[int]] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not self.image_shapes:
            self.image_shapes = {c: list(self.image_shape) for c in self.cameras}

    @classmethod
    def from_dataset(cls, ds) -> "DatasetMeta":
        stats = ds.stats
        state_mean = stats["observation.state"]["mean"] if ds.state_dim else np.zeros(0)
        state_std = stats["observation.state"]["std"] if ds.state_dim else np.ones(0)
        return cls(action_dim=int(ds.action_dim), state_dim=int(ds.state_dim), cameras=list(ds.cameras),
                   image_shape=[int(s) for s in ds.image_shape], tasks=list(ds.tasks), fps=float(ds.fps),
                   action_low=np.asarray(stats["action"]["min"], dtype=float).ravel().tolist(),
                   action_high=np.asarray(stats["action"]["max"], dtype=float).ravel().tolist(),
                   state_mean=np.asarray(state_mean, dtype=float).ravel().tolist(),
                   state_std=np.asarray(state_std, dtype=float).ravel().tolist(),
                   image_shapes={c: [int(s) for s in ds.image_shapes[c]] for c in ds.cameras})

    def to_dict(self) -> dict:
        return asdict(self)
