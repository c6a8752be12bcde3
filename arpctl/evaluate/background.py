"""`--eval-async`: the evaluations during training run in a process of their own while training goes on.

A training process on one thread leaves the second core of a 2-core machine idle, and evaluation
was about 40% of a quality cell's time: in the background it overlaps the training, and only the
final evaluation is waited for. The evaluations are the in-process ones (`PeriodicEvaluator`): the
same weights (a snapshot of each due epoch), the same episode seeds, the same thread count, so
eval.jsonl holds the same lines.

Each due epoch's weights go to RUN/eval-pending/epoch-NNNNNN.pt before the background process is
told; it deletes the file once the evaluation is in eval.jsonl. A killed run keeps the snapshots
whose evaluation had not landed, and a resumed run evaluates them first. The last epoch waits for
every evaluation before its checkpoint says the stage is done, so a finished stage has them all.
"""

from __future__ import annotations

import io
import logging
import multiprocessing
import queue
from pathlib import Path

import torch

from arpctl.evaluate.rollout import EvaluationLog, PeriodicEvaluator, evaluation_summary
from arpctl.train.run_folder import PENDING_DIR, pending_epochs, snapshot_path
from arpctl.util.errors import ArpctlError
from arpctl.util.fsutil import atomic_write_bytes
from arpctl.util.progress import Progress

log = logging.getLogger("arpctl")

_POLL_S = 1.0


def _serve(inbox, outbox, run_dir: Path, cfg, meta, task: str, episodes: int, seed: int, execute_steps: int,
           env_factory, device: str) -> None:
    """The background process: build the policy once, then evaluate each epoch's snapshot it is sent."""
    from arpctl.models import build_policy

    if cfg.train.threads > 0:
        torch.set_num_threads(cfg.train.threads)  # as the training process: the same plans, digit for digit
    epoch = None
    try:
        policy = build_policy(cfg, meta).to(device).eval()
        env = env_factory(task)  # the only simulator of this run: one EGL context per process
        evaluations = EvaluationLog(run_dir)
        try:
            while (epoch := inbox.get()) is not None:
                path = snapshot_path(run_dir, epoch)
                policy.load_state_dict(torch.load(path, map_location=device, weights_only=True))
                result = evaluations.append(evaluation_summary(policy, env, task, epoch, episodes, seed,
                                                               execute_steps, progress=False))
                path.unlink()
                outbox.put(("done", epoch, result))
        finally:
            env.close()
    except KeyboardInterrupt:
        return
    except BaseException as err:  # reported to the training process, which raises it
        outbox.put(("error", epoch, f"{type(err).__name__}: {err}"))


class BackgroundEvaluator(PeriodicEvaluator):
    """PeriodicEvaluator's evaluations in a spawned process; `evaluate` returns at once except at the
    last epoch, which waits for all of them."""

    def __init__(self, run_dir: Path, cfg, meta, task: str, env_factory, progress: bool = True):
        super().__init__(run_dir, task, cfg.train.eval_every, cfg.train.eval_episodes, cfg.train.seed,
                         cfg.train.execute_steps, env_factory, progress)
        self.run_dir, self.cfg, self.meta = Path(run_dir), cfg, meta
        self.total_epochs = cfg.train.policy_epochs
        self.in_flight: list[int] = []    # sent to the process, in order
        self.resubmit: list[int] = []     # left by a killed run, sent before anything new
        self._proc = self._inbox = self._outbox = None

    def forget_from(self, epoch: int) -> None:
        super().forget_from(epoch)
        folder = self.run_dir / PENDING_DIR
        for leftover in folder.glob(".*") if folder.is_dir() else ():
            leftover.unlink(missing_ok=True)  # a snapshot cut by a kill mid-write
        for pending in pending_epochs(self.run_dir):
            if pending >= epoch:
                snapshot_path(self.run_dir, pending).unlink()  # that epoch is trained again
            else:
                self.resubmit.append(pending)
        if self.resubmit:
            log.info("eval: first, the evaluations a stopped run left pending (epochs %s)",
                     ", ".join(map(str, self.resubmit)))

    def evaluate(self, policy, epoch: int) -> dict:
        self._collect(wait=False)
        state = {k: v.detach().cpu() for k, v in policy.state_dict().items()}
        buffer = io.BytesIO()
        torch.save(state, buffer)
        atomic_write_bytes(snapshot_path(self.run_dir, epoch), buffer.getvalue())
        if self._proc is None:
            self._start(str(next(policy.parameters()).device))
        for pending in [*self.resubmit, epoch]:
            self._inbox.put(pending)
            self.in_flight.append(pending)
        self.resubmit = []
        if epoch < self.total_epochs:
            return {}
        return self._collect(wait=True)

    def _start(self, device: str) -> None:
        # spawn, not fork: a forked child would inherit the parent's torch threads and GL state
        context = multiprocessing.get_context("spawn")
        self._inbox, self._outbox = context.Queue(), context.Queue()
        self._proc = context.Process(target=_serve, daemon=True, name="arpctl-eval",
                                     args=(self._inbox, self._outbox, self.run_dir, self.cfg, self.meta, self.task,
                                           self.episodes, self.seed, self.execute_steps, self.env_factory, device))
        self._proc.start()

    def _collect(self, wait: bool) -> dict:
        """Log the evaluations that have landed; with `wait`, all of them (a bar while it waits).
        Returns the last one's rate and top-5 score."""
        result: dict = {}
        bar = Progress(len(self.in_flight), "eval (background)", unit="eval", enabled=wait and self.progress)
        with bar:
            while self.in_flight:
                try:
                    kind, epoch, payload = self._outbox.get(timeout=_POLL_S) if wait else self._outbox.get_nowait()
                except queue.Empty:
                    if not self._proc.is_alive():
                        raise ArpctlError(f"eval: the background evaluation process died (exit code "
                                          f"{self._proc.exitcode}) before evaluating epoch {self.in_flight[0]}")
                    if wait:
                        bar.refresh()
                        continue
                    break
                if kind == "error":
                    what = "could not start" if epoch is None else f"of epoch {epoch} failed"
                    raise ArpctlError(f"eval: the background evaluation {what}: {payload}")
                self.in_flight.remove(epoch)
                result = payload
                log.info("eval: epoch %d, success %.0f%% (top-5 score so far %.1f%%)", epoch,
                         100 * payload["success_rate"], 100 * payload["score_top5"])
                bar.update(1)
        return result

    def close(self) -> None:
        """Stop the process. Evaluations still in flight (a failed or interrupted run) are dropped
        here; their snapshots stay, for a resumed run."""
        if self._proc is None:
            return
        if self.in_flight:
            self._proc.terminate()
        else:
            self._inbox.put(None)
        self._proc.join(timeout=30)
        if self._proc.is_alive():
            self._proc.kill()
        self._proc = None
        folder = self.run_dir / PENDING_DIR
        if folder.is_dir() and not any(folder.iterdir()):
            folder.rmdir()  # every evaluation landed
