"""`--eval-workers N`: simulator processes, each with its own environment and renderer context.

A worker only steps its environment: it resets to a seed, or executes a chunk of actions and sends
back what the next plan looks at. The policy stays in the parent, which plans for the episodes of
every worker in one batch. No torch is imported here, so a worker starts quickly.
"""

from __future__ import annotations

import multiprocessing
from dataclasses import dataclass, field

import numpy as np

from arpctl.util.errors import ArpctlError


@dataclass
class ChunkResult:
    """What executing one planned chunk gave: the observations the window keeps, per-step rewards, ..."""
    looked: list[dict] = field(default_factory=list)
    frames: list[np.ndarray] = field(default_factory=list)
    rewards: list[float] = field(default_factory=list)
    success: bool = False
    done: bool = False


def execute_chunk(env, chunk: np.ndarray, history: int, camera: str, record_video: bool) -> ChunkResult:
    result = ChunkResult()
    for k, action in enumerate(chunk):
        # render only the frames the next plan looks at (or the video needs): rendering dominates
        look = k == len(chunk) - 1 or history > 1
        obs, reward, done, info = env.step(np.clip(action, -1.0, 1.0), render=look or record_video)
        result.rewards.append(float(reward))
        result.success = result.success or bool(info.get("success", False))
        if record_video:
            result.frames.append(obs["images"][camera])
        if look:
            result.looked.append(obs)
        if done:
            result.done = True
            break
    return result


def _serve(conn, env_factory, task: str) -> None:
    env = env_factory(task)  # created here: one EGL context per process, never shared
    try:
        while True:
            message = conn.recv()
            if message[0] == "reset":
                conn.send(env.reset(seed=message[1]))
            elif message[0] == "chunk":
                conn.send(execute_chunk(env, *message[1:]))
            else:
                return
    except (EOFError, KeyboardInterrupt):
        return
    finally:
        env.close()


class EvalWorkers:
    """N simulator processes for one task; `reset` and `execute` talk to one of them by index."""

    def __init__(self, env_factory, task: str, count: int):
        # spawn, not fork: a forked child would inherit the parent's torch threads and GL state
        context = multiprocessing.get_context("spawn")
        self.task, self.count = task, count
        self._conns, self._procs = [], []
        for _ in range(count):
            parent, child = context.Pipe()
            proc = context.Process(target=_serve, args=(child, env_factory, task), daemon=True)
            proc.start()
            child.close()
            self._conns.append(parent)
            self._procs.append(proc)

    def send_reset(self, worker: int, seed: int) -> None:
        self._conns[worker].send(("reset", seed))

    def send_chunk(self, worker: int, chunk: np.ndarray, history: int, camera: str, record_video: bool) -> None:
        self._conns[worker].send(("chunk", chunk, history, camera, record_video))

    def receive(self, worker: int):
        try:
            return self._conns[worker].recv()
        except (EOFError, ConnectionError):
            code = self._procs[worker].exitcode
            raise ArpctlError(f"--eval-workers: simulator worker {worker} for {self.task} died "
                              f"(exit code {code})") from None

    def close(self) -> None:
        for conn in self._conns:
            try:
                conn.send(("close",))
            except (BrokenPipeError, OSError):
                pass
        for proc in self._procs:
            proc.join(timeout=10)
            if proc.is_alive():
                proc.terminate()
        self._conns, self._procs = [], []
