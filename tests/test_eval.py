"""`arpctl eval` in real Meta-World rollouts, and periodic evaluation during training."""

import json

import pytest

from arpctl.cli import main
from mw_fixtures import TASK, TINY, train_tiny


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    # evaluation every policy epoch during training: 2 epochs -> 2 evaluations of 1 episode
    return train_tiny(tmp_path_factory.mktemp("eval"), "--tokenizer-epochs", "1", "--policy-epochs", "2",
                      "--steps-per-epoch", "2", "--eval-every", "1", "--eval-episodes", "1")


def test_periodic_evaluation_reports_top5_score(trained):
    _, run = trained
    evals = [json.loads(line) for line in (run / "eval.jsonl").read_text().splitlines()]
    assert [e["epoch"] for e in evals] == [1, 2]
    assert all(e["task"] == TASK and e["episodes"] == 1 for e in evals)
    # the per-episode outcomes the ablation tables bootstrap, consistent with the rate
    assert all(e["successes"] in ([0], [1]) and e["success_rate"] == e["successes"][0] for e in evals)
    last = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()][-1]
    assert last["score_top5"] == pytest.approx(sum(e["success_rate"] for e in evals) / 2)


def test_metaworld_rollout_reports_success_from_the_env(trained, tmp_path, capsys):
    _, run = trained
    videos = tmp_path / "videos"
    assert main(["eval", str(run), "--env", "metaworld", "--episodes", "2", "--seed", "3",
                 "--video", str(videos), "--no-progress"]) == 0
    lines = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    episodes, summary = lines[:-1], lines[-1]
    assert len(episodes) == 2 and summary["summary"] is True and summary["episodes"] == 2
    for ep in episodes:
        assert isinstance(ep["success"], bool) and 0 < ep["length"] <= 500
        # an episode only ends before Meta-World's 500 steps when the env said success
        assert ep["success"] or ep["length"] == 500
        assert (videos / ep["video"].split("/")[-1]).stat().st_size > 1000
    assert summary["success_rate"] == sum(e["success"] for e in episodes) / 2
    assert summary["mean_return"] == pytest.approx(sum(e["return"] for e in episodes) / 2, abs=1e-3)
    assert len({e["seed"] for e in episodes}) == 2


def test_eval_of_unknown_task_and_unfinished_run(trained, tmp_path, capsys):
    demos, run = trained
    assert main(["eval", str(run), "--task", "reach-v3", "--episodes", "1"]) == 2
    assert TASK in capsys.readouterr().err
    assert main(["train", str(demos), "--out", str(tmp_path / "tok"), *TINY, "--stage", "tokenizer",
                 "--tokenizer-epochs", "1", "--steps-per-epoch", "1"]) == 0
    assert main(["eval", str(tmp_path / "tok"), "--episodes", "1"]) == 1
    assert "policy stage is not finished" in capsys.readouterr().err
