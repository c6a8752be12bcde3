"""The Stage II weight average (`--policy-ema`): what it computes, where it is used, and that
`--resume` continues it exactly."""

import json

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from arpctl.train.ema import WeightAverage
from test_train import assert_same_weights, demos, train  # noqa: F401 (the fixture)


def test_the_average_follows_the_warmed_up_decay_and_swaps_back():
    layer = torch.nn.Linear(2, 1)
    average = WeightAverage(layer, 0.9)
    expected = layer.weight.detach().clone()
    for step in range(30):
        with torch.no_grad():
            layer.weight.add_(1.0)
        average.update(step)
        decay = min(0.9, (1 + step) / (10 + step))
        expected = decay * expected + (1 - decay) * layer.weight.detach()
    live = layer.weight.detach().clone()
    with average.applied():
        assert torch.allclose(layer.weight, expected)
        assert not torch.allclose(layer.weight, live)
        assert torch.equal(average.live_weights()["weight"], live)
    assert torch.equal(layer.weight, live)
    average.apply_for_good()
    assert torch.allclose(layer.weight, expected)


@pytest.mark.parametrize("decay", ["1.0", "-0.5", "nan"])
def test_a_decay_outside_zero_to_one_is_a_usage_error(demos, tmp_path, decay, capsys):
    assert train(demos, tmp_path / "run", "--policy-ema", decay) == 2
    assert "policy-ema" in capsys.readouterr().err
    assert not (tmp_path / "run").exists()


def test_the_average_is_saved_and_a_resumed_run_continues_it_exactly(demos, tmp_path, monkeypatch):
    opts = ["--tokenizer-epochs", "1", "--policy-epochs", "3", "--steps-per-epoch", "3", "--policy-ema", "0.9"]
    assert train(demos, tmp_path / "a", *opts) == 0
    policy = tmp_path / "a" / "policy"
    averaged, live = load_file(str(policy / "model.safetensors")), load_file(str(policy / "live.safetensors"))
    assert set(live) <= set(averaged)
    assert any(not torch.equal(averaged[k], live[k]) for k in live)

    import arpctl.train.loop as training

    real, calls = training.to_tensors, {"n": 0}

    def interrupt_in_the_second_policy_epoch(batch):
        calls["n"] += 1
        if calls["n"] == 3 + 2 + 3 + 2:  # tokenizer (3 steps + 2 val batches) + 1 policy epoch + 2
            raise KeyboardInterrupt
        return real(batch)

    monkeypatch.setattr(training, "to_tensors", interrupt_in_the_second_policy_epoch)
    assert train(demos, tmp_path / "b", *opts) == 130
    assert json.loads((tmp_path / "b" / "policy" / "state.json").read_text())["epoch"] == 1
    monkeypatch.setattr(training, "to_tensors", real)
    # the average is part of what is learnt: a resume may not change it
    assert train(demos, tmp_path / "b", *opts[:-1], "0.5", "--resume") == 2
    assert train(demos, tmp_path / "b", *opts, "--resume") == 0
    assert_same_weights(policy, tmp_path / "b" / "policy")
    resumed_live = load_file(str(tmp_path / "b" / "policy" / "live.safetensors"))
    for key in live:
        assert np.array_equal(live[key].numpy(), resumed_live[key].numpy()), key


def test_without_the_average_no_live_weights_are_written(demos, tmp_path):
    assert train(demos, tmp_path / "run", "--tokenizer-epochs", "1", "--policy-epochs", "1",
                 "--steps-per-epoch", "2") == 0
    assert not (tmp_path / "run" / "policy" / "live.safetensors").exists()


def test_validation_and_the_saved_model_hold_the_average_of_every_step(demos, tmp_path, monkeypatch):
    import arpctl.train.ema as ema
    import arpctl.train.loop as training

    real_update, real_evaluate = ema.WeightAverage.update, training.evaluate_in_batches
    expected, seen = {}, {}

    def fold_by_hand(self, step):
        if not expected:
            expected.update({n: s.clone() for n, s in zip(self.names, self.shadow)})
        decay = min(0.9, (1 + step) / (10 + step))
        for n, p in zip(self.names, self.params):
            expected[n] = decay * expected[n] + (1 - decay) * p.detach()
        real_update(self, step)

    def remember_the_weights(fn, *args, **kwargs):
        seen["weights"] = {k: v.detach().clone() for k, v in fn.__self__.state_dict().items()}
        return real_evaluate(fn, *args, **kwargs)

    monkeypatch.setattr(ema.WeightAverage, "update", fold_by_hand)
    monkeypatch.setattr(training, "evaluate_in_batches", remember_the_weights)
    assert train(demos, tmp_path / "run", "--tokenizer-epochs", "1", "--policy-epochs", "2",
                 "--steps-per-epoch", "3", "--policy-ema", "0.9") == 0
    saved = load_file(str(tmp_path / "run" / "policy" / "model.safetensors"))
    assert expected and all(torch.allclose(saved[k], v, atol=1e-6) for k, v in expected.items())
    # the last validation is the last policy epoch's: it ran on the average too
    assert all(torch.allclose(seen["weights"][k], v, atol=1e-6) for k, v in expected.items())
