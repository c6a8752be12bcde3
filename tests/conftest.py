import os

os.environ.setdefault("MUJOCO_GL", "egl")

import torch  # noqa: E402

# Two cores, two pytest workers: one thread each keeps them from fighting.
torch.set_num_threads(1)
