import json

import pytest
import torch
from safetensors.torch import load_file

from arpctl.train.checkpoint import load_stage, restore_rng, save_stage, stage_state
from arpctl.util.errors import ArpctlError


def _model_and_opt(seed=0):
    torch.manual_seed(seed)
    model = torch.nn.Sequential(torch.nn.Linear(4, 8), torch.nn.ReLU(), torch.nn.Linear(8, 2))
    opt = torch.optim.AdamW(model.parameters(), lr=1e-2)
    for _ in range(3):
        opt.zero_grad()
        model(torch.randn(5, 4)).pow(2).mean().backward()
        opt.step()
    return model, opt


def test_round_trip_restores_weights_optimizer_and_rng(tmp_path):
    model, opt = _model_and_opt()
    save_stage(tmp_path / "stage", model, opt, {"epoch": 3, "step": 9, "done": False})
    expected_next = torch.rand(3)  # what the RNG gives right after the save

    other, other_opt = _model_and_opt(seed=1)
    state = load_stage(tmp_path / "stage", other, other_opt)
    assert state["epoch"] == 3 and "optimizer" not in state
    for a, b in zip(model.state_dict().values(), other.state_dict().values()):
        assert torch.equal(a, b)
    after_load = torch.get_rng_state()
    restore_rng(tmp_path / "stage", rank=0, device=torch.device("cpu"))
    assert torch.equal(torch.rand(3), expected_next)
    # loading weights (as eval does) leaves the caller's RNG alone; only a resuming trainer restores it
    torch.set_rng_state(after_load)
    assert not torch.equal(torch.rand(3), expected_next)
    # one more identical optimizer step keeps both in lockstep (moments were restored)
    x = torch.randn(5, 4)
    for m, o in ((model, opt), (other, other_opt)):
        o.zero_grad()
        m(x).pow(2).mean().backward()
        o.step()
    for a, b in zip(model.parameters(), other.parameters()):
        assert torch.equal(a, b)


def test_files_are_safetensors_and_json(tmp_path):
    model, opt = _model_and_opt()
    save_stage(tmp_path / "stage", model, opt, {"epoch": 1, "step": 3, "done": True})
    assert set(load_file(str(tmp_path / "stage" / "model.safetensors"))) == set(model.state_dict())
    assert json.loads((tmp_path / "stage" / "state.json").read_text())["done"] is True
    assert stage_state(tmp_path / "stage")["step"] == 3


def test_crash_while_saving_keeps_the_previous_checkpoint(tmp_path, monkeypatch):
    model, opt = _model_and_opt()
    save_stage(tmp_path / "stage", model, opt, {"epoch": 1, "step": 3, "done": False})

    import arpctl.train.checkpoint as checkpoint

    def boom(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(checkpoint, "save_file", boom)
    with pytest.raises(KeyboardInterrupt):
        save_stage(tmp_path / "stage", model, opt, {"epoch": 2, "step": 6, "done": False})
    assert stage_state(tmp_path / "stage")["epoch"] == 1
    assert [p.name for p in tmp_path.iterdir()] == ["stage"]


def test_corrupt_weights_are_a_clear_error(tmp_path):
    model, opt = _model_and_opt()
    save_stage(tmp_path / "stage", model, opt, {"epoch": 1, "step": 3, "done": True})
    (tmp_path / "stage" / "model.safetensors").write_bytes(b"not a safetensors file")
    with pytest.raises(ArpctlError, match="model.safetensors"):
        load_stage(tmp_path / "stage", model, None)


def _steps(model, opt, inputs):
    for x in inputs:
        opt.zero_grad()
        model(x).pow(2).mean().backward()
        opt.step()


def test_the_fused_adamw_steps_as_torchs_default_and_resumes_its_checkpoints(tmp_path):
    from arpctl.train.optimizer import adamw

    inputs = [torch.randn(5, 4, generator=torch.Generator().manual_seed(i)) for i in range(6)]
    model, opt = _model_and_opt()
    fused_model, _ = _model_and_opt()
    fused = adamw(fused_model.parameters(), 1e-2, 1e-2, torch.device("cpu"))
    default = torch.optim.AdamW(model.parameters(), lr=1e-2, weight_decay=1e-2)
    assert fused.defaults["fused"] is True and not default.defaults["fused"]
    fused_model.load_state_dict(model.state_dict())
    _steps(model, default, inputs[:3])
    _steps(fused_model, fused, inputs[:3])
    for a, b in zip(model.parameters(), fused_model.parameters()):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)
    # a checkpoint of the default optimiser (runs before the fused one) resumes under the fused one
    save_stage(tmp_path / "stage", model, default, {"epoch": 3, "step": 3, "done": False})
    resumed_model, _ = _model_and_opt(seed=1)
    resumed = adamw(resumed_model.parameters(), 1e-2, 1e-2, torch.device("cpu"))
    load_stage(tmp_path / "stage", resumed_model, resumed)
    _steps(model, default, inputs[3:])
    _steps(resumed_model, resumed, inputs[3:])
    for a, b in zip(model.parameters(), resumed_model.parameters()):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)
