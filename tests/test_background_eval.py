"""`--eval-async`: evaluations during training in a process of their own, real Meta-World rollouts."""

import json
import shutil

import pytest
import torch

from arpctl.cli import main
from arpctl.config import RunConfig
from arpctl.envs.metaworld import metaworld_env_factory
from arpctl.evaluate import rollout
from arpctl.evaluate.background import BackgroundEvaluator
from arpctl.train.run_folder import PENDING_DIR, describe_run, format_run, load_policy, read_run_config, snapshot_path
from arpctl.util.errors import ArpctlError
from arpctl.util.jsonl import read_jsonl
from mw_fixtures import TASK, TINY, collect_demos

EVAL = ["--tokenizer-epochs", "1", "--policy-epochs", "3", "--steps-per-epoch", "2", "--eval-every", "1",
        "--eval-episodes", "2", "--threads", "1"]


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("background")
    demos = collect_demos(root)
    for mode in ("off", "on"):
        assert main(["train", str(demos), "--out", str(root / mode), *TINY, *EVAL, "--eval-async", mode]) == 0
    return root


def test_background_evaluations_are_the_in_process_ones(runs):
    on, off = read_jsonl(runs / "on" / "eval.jsonl"), read_jsonl(runs / "off" / "eval.jsonl")
    assert [e["epoch"] for e in on] == [1, 2, 3]
    assert on == off
    # training did not notice: every metric but the clock, and the last epoch's score, as in-process
    metrics = {mode: [{k: v for k, v in m.items() if k != "time_s"} for m in read_jsonl(runs / mode / "metrics.jsonl")]
               for mode in ("on", "off")}
    assert metrics["on"][-1]["score_top5"] == metrics["off"][-1]["score_top5"]
    strip = lambda ms: [{k: v for k, v in m.items() if k not in ("success_rate", "score_top5")} for m in ms]
    assert strip(metrics["on"]) == strip(metrics["off"])
    assert not (runs / "on" / PENDING_DIR).exists()  # every snapshot was evaluated and removed


def _evaluator(run, policy_epochs: int):
    cfg, meta, _ = read_run_config(run)
    cfg.train.policy_epochs = policy_epochs
    policy = load_policy(run, cfg, meta)
    return BackgroundEvaluator(run, cfg, meta, TASK, metaworld_env_factory(meta), progress=False), policy


def test_a_resumed_run_evaluates_what_a_killed_one_left_first(runs, tmp_path):
    run = tmp_path / "run"
    shutil.copytree(runs / "on", run)
    evaluations = read_jsonl(run / "eval.jsonl")
    # killed after epoch 3's checkpoint: the evaluations of epochs 2 and 3 had not landed; epoch 4's
    # snapshot was written but its checkpoint was not, so epoch 4 is trained again
    (run / "eval.jsonl").write_text(json.dumps(evaluations[0]) + "\n")
    evaluator, policy = _evaluator(run, policy_epochs=4)
    snapshot_path(run, 2).parent.mkdir()
    for epoch in (2, 3, 4):
        torch.save(policy.state_dict(), snapshot_path(run, epoch))
    assert describe_run(run)["evaluations"]["pending"] == [2, 3, 4]
    assert "epochs 2, 3, 4 have not run" in format_run(describe_run(run))
    try:
        evaluator.forget_from(4)
        assert not snapshot_path(run, 4).exists() and evaluator.resubmit == [2, 3]
        result = evaluator.evaluate(policy, 4)  # the last epoch: waits for all three
    finally:
        evaluator.close()
    lines = read_jsonl(run / "eval.jsonl")
    assert [e["epoch"] for e in lines] == [1, 2, 3, 4]
    # epochs 2-4 evaluated the same weights (the final ones) on the same seeds, so they agree
    assert len({json.dumps({k: v for k, v in e.items() if k != "epoch"}) for e in lines[1:]}) == 1
    assert result["success_rate"] == lines[3]["success_rate"]
    assert not (run / PENDING_DIR).exists()


def test_a_failed_background_evaluation_stops_training_and_keeps_its_snapshot(runs, tmp_path):
    run = tmp_path / "run"
    shutil.copytree(runs / "on", run)
    evaluator, policy = _evaluator(run, policy_epochs=4)
    snapshot_path(run, 3).parent.mkdir(exist_ok=True)
    snapshot_path(run, 3).write_bytes(b"not a checkpoint")
    try:
        evaluator.forget_from(4)
        with pytest.raises(ArpctlError, match="background evaluation of epoch 3 failed"):
            evaluator.evaluate(policy, 4)
    finally:
        evaluator.close()
    assert snapshot_path(run, 3).exists()  # a resume evaluates it again
    assert describe_run(run)["evaluations"]["pending"] == [3, 4]


def test_auto_runs_in_the_background_only_where_a_core_is_spare(monkeypatch):
    cfg = RunConfig()
    monkeypatch.setattr(rollout, "available_cores", lambda: 2)
    cfg.train.device, cfg.train.threads = "cpu", 1
    assert rollout.evaluates_in_background(cfg)
    cfg.train.threads = 0  # torch's default: every core trains
    assert not rollout.evaluates_in_background(cfg)
    cfg.train.threads = 2
    assert not rollout.evaluates_in_background(cfg)
    cfg.train.threads, cfg.train.eval_workers = 1, 2
    assert not rollout.evaluates_in_background(cfg)
    cfg.train.eval_async = "on"
    cfg.train.eval_workers = 0
    cfg.train.threads = 0
    assert rollout.evaluates_in_background(cfg)
    cfg.train.eval_async, cfg.train.threads = "off", 1
    assert not rollout.evaluates_in_background(cfg)


def test_on_with_eval_workers_is_refused_before_any_work(tmp_path, capsys):
    out = tmp_path / "run"
    code = main(["train", str(tmp_path / "no-data"), "--out", str(out), "--eval-every", "1",
                 "--eval-async", "on", "--eval-workers", "2", "--no-progress"])
    assert code == 2 and "train.eval_async" in capsys.readouterr().err
    assert not out.exists()
