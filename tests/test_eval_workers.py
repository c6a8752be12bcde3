"""`--eval-workers N`: episodes in simulator processes with batched planning give a serial run's records (a tiny
model: a trained one's batched plans round differently, see benchmarks/eval_speed.py)."""

import json

import pytest

from arpctl.cli import main
from mw_fixtures import train_tiny


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    return train_tiny(tmp_path_factory.mktemp("workers"), "--tokenizer-epochs", "2", "--policy-epochs", "2",
                      "--steps-per-epoch", "3")[1]


def episodes(capsys, *args):
    capsys.readouterr()
    assert main(["eval", *args, "--no-progress"]) == 0
    lines = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    return lines[:-1], lines[-1]


def test_workers_give_the_serial_records(run, capsys):
    serial, serial_summary = episodes(capsys, str(run), "--episodes", "3", "--seed", "5", "--device", "cpu")
    parallel, parallel_summary = episodes(capsys, str(run), "--episodes", "3", "--seed", "5", "--device", "cpu",
                                          "--eval-workers", "2")
    assert parallel == serial
    assert parallel_summary == serial_summary


def test_a_sampling_policy_draws_per_episode(run):
    # top-k sampling: each episode plans alone with its own generator, so the draws match a serial run
    from arpctl.envs.metaworld import metaworld_env_factory
    from arpctl.evaluate.driver import load_finished_policy
    from arpctl.evaluate.rollout import evaluate_policy, open_envs

    cfg, meta, policy = load_finished_policy(run, "cpu")
    assert not policy.samples_actions  # greedy tokens, a deterministic IRH
    policy.cfg.prior.top_k, policy.cfg.prior.temperature = 5, 1.0
    assert policy.samples_actions
    factory = metaworld_env_factory(meta, max_steps=40)
    results = []
    for workers in (0, 2):
        envs = open_envs(factory, meta.tasks[0], workers)
        try:
            results.append(list(evaluate_policy(policy, envs, meta.tasks[0], 3, 1, 4, progress=False)))
        finally:
            envs.close()
    assert results[0] == results[1]
    assert len({r["return"] for r in results[0]}) == 3   # three different episodes, not one repeated
