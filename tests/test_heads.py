import pytest
import torch
import torch.nn.functional as F

from arpctl.config import HeadConfig
from arpctl.util.errors import UsageError
from arpctl.heads import HEADS, build_head

B, C, H, D = 32, 12, 8, 2
TRAINED = [name for name in HEADS if name != "none"]


def fixed_batch() -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """A residual that is a function of both cond and base, so a head must use both."""
    gen = torch.Generator().manual_seed(0)
    cond = torch.randn(B, C, generator=gen)
    base = torch.randn(B, H, D, generator=gen)
    w = torch.randn(C, H * D, generator=gen) / C ** 0.5
    residual = 0.5 * torch.tanh(cond @ w).view(B, H, D) + 0.3 * base.flip(1)
    return cond, base, residual


def make(name: str, **overrides) -> torch.nn.Module:
    torch.manual_seed(0)
    return build_head(name, C, H, D, HeadConfig(name=name, hidden=64, layers=2, **overrides))


def count_passes(head) -> list[int]:
    calls = [0]
    head.net.register_forward_hook(lambda *_: calls.__setitem__(0, calls[0] + 1))
    return calls


def train(head, steps: int, lr: float = 3e-3) -> None:
    cond, base, residual = fixed_batch()
    opt = torch.optim.Adam(head.parameters(), lr=lr)
    for _ in range(steps):
        loss, _ = head.loss(cond, base, residual)
        opt.zero_grad()
        loss.backward()
        opt.step()


def test_registry_and_unknown_name():
    assert set(HEADS) == {"none", "mlp", "irh", "ddpm", "flow"}
    for name, cls in HEADS.items():
        assert cls.name == name
    with pytest.raises(UsageError, match="--head"):
        build_head("gru", C, H, D, HeadConfig())


@pytest.mark.parametrize("name", list(HEADS))
@pytest.mark.parametrize("batch", [1, 5])
def test_sample_shape_and_untrained_heads_start_at_zero(name, batch):
    head = make(name).eval()
    cond, base = torch.randn(batch, C), torch.randn(batch, H, D)
    with torch.no_grad():
        out = head.sample(cond, base, generator=torch.Generator().manual_seed(0))
    assert out.shape == (batch, H, D) and torch.isfinite(out).all()
    if name in ("none", "mlp", "irh"):
        # zero-initialised output layer: refinement starts as the identity on the base chunk
        assert torch.count_nonzero(out) == 0


def test_none_head_has_no_parameters_and_zero_loss():
    head = make("none")
    cond, base, residual = fixed_batch()
    loss, logs = head.loss(cond, base, residual)
    assert list(head.parameters()) == [] and head.passes_per_sample == 0
    assert loss.item() == 0.0 and not loss.requires_grad and logs == {}


@pytest.mark.parametrize("name", TRAINED)
def test_loss_falls_on_a_fixed_batch(name):
    head = make(name)
    cond, base, residual = fixed_batch()

    def fixed_noise_loss() -> float:
        with torch.no_grad():
            return head.loss(cond, base, residual, generator=torch.Generator().manual_seed(1))[0].item()

    before = fixed_noise_loss()
    train(head, 150)
    after = fixed_noise_loss()
    assert after < 0.5 * before, (before, after)


@pytest.mark.parametrize("name, overrides", [
    ("mlp", {}), ("irh", {}), ("irh", {"irh_steps": 3, "step_weights": "mip"}), ("flow", {}),
    ("ddpm", {"ddpm_infer_steps": 10}),
])
def test_trained_sample_beats_predicting_zero(name, overrides):
    head = make(name, **overrides)
    train(head, 300)
    cond, base, residual = fixed_batch()
    with torch.no_grad():
        out = head.eval().sample(cond, base, generator=torch.Generator().manual_seed(0))
    error, zero = F.mse_loss(out, residual).item(), residual.pow(2).mean().item()
    # the deterministic regressors should nail a fixed batch; the generative heads only beat zero
    factor = 0.05 if name in ("mlp", "irh") else 0.5
    assert error < factor * zero, (error, zero)


@pytest.mark.parametrize("steps", [1, 2, 3, 5])
def test_irh_inference_makes_exactly_k_passes(steps):
    head = make("irh", irh_steps=steps)
    calls = count_passes(head)
    cond, base, _ = fixed_batch()
    head.sample(cond, base)
    assert head.passes_per_sample == steps and calls[0] == steps
    assert torch.allclose(head.times, torch.tensor([0.9 * i / max(1, steps - 1) for i in range(steps)]))


def perturbed(head):
    """Random weights everywhere (the zero output layer would make every formula check trivial)."""
    gen = torch.Generator().manual_seed(3)
    with torch.no_grad():
        for p in head.parameters():
            p.copy_(torch.randn(p.shape, generator=gen) * 0.2)
    return head


@pytest.mark.parametrize("weights, w0, w1", [
    ("uniform", 0.5, 0.5),
    ("mip", (1 / 0.81) / (1 / 0.81 + 100.0), 100.0 / (1 / 0.81 + 100.0)),
])
def test_irh_two_step_loss_is_algorithm_1(weights, w0, w1):
    head = perturbed(make("irh", irh_steps=2, rho_fix=0.9, sigma=1.0, step_weights=weights))
    cond, base, da = fixed_batch()
    eps = torch.randn(da.shape, generator=torch.Generator().manual_seed(5))

    def R(x, rho):
        return head.net(head.net.embed_context(cond, base), x, torch.tensor([rho]))

    x_rho = da + (1 - 0.9) * 1.0 * eps
    by_hand = w0 * (R(torch.zeros_like(da), 0.0) - da).pow(2).mean() + w1 * (R(x_rho, 0.9) - da).pow(2).mean()
    loss, logs = head.loss(cond, base, da, noise=eps)
    torch.testing.assert_close(loss, by_hand)
    assert set(logs) == {"irh_mse_step0", "irh_mse_step1"}
    # inference: d0 = R(0, 0, C); d1 = R(d0, rho_fix, C)
    d1 = R(R(torch.zeros_like(da), 0.0), 0.9)
    torch.testing.assert_close(head.sample(cond, base), d1)


def test_the_l1_option_trains_irh_and_mlp_on_the_absolute_error_of_the_same_passes():
    cond, base, da = fixed_batch()
    eps = torch.randn(da.shape, generator=torch.Generator().manual_seed(5))
    irh = perturbed(make("irh", irh_steps=2, rho_fix=0.9, loss="l1"))

    def R(x, rho):
        return irh.net(irh.net.embed_context(cond, base), x, torch.tensor([rho]))

    by_hand = 0.5 * (R(torch.zeros_like(da), 0.0) - da).abs().mean() + 0.5 * (R(da + 0.1 * eps, 0.9) - da).abs().mean()
    loss, logs = irh.loss(cond, base, da, noise=eps)
    torch.testing.assert_close(loss, by_hand)
    assert set(logs) == {"irh_l1_step0", "irh_l1_step1"}
    mlp = perturbed(make("mlp", loss="l1"))
    pred = mlp.sample(cond, base)
    loss, logs = mlp.loss(cond, base, da)
    torch.testing.assert_close(loss, (pred - da).abs().mean())
    assert not torch.allclose(loss, (pred - da).pow(2).mean()) and set(logs) == {"refine_l1"}
    with pytest.raises(UsageError, match="head.loss"):
        HeadConfig(loss="huber").validate()


def test_irh_noise_reaches_the_loss_and_one_step_is_plain_regression():
    head = perturbed(make("irh", irh_steps=2))
    cond, base, da = fixed_batch()
    a = head.loss(cond, base, da, noise=torch.zeros_like(da))[0]
    b = head.loss(cond, base, da, noise=torch.ones_like(da))[0]
    assert not torch.allclose(a, b)
    one = perturbed(make("irh", irh_steps=1))
    expected = (one.net(one.net.embed_context(cond, base), torch.zeros_like(da), torch.zeros(1)) - da).pow(2).mean()
    torch.testing.assert_close(one.loss(cond, base, da, noise=torch.ones_like(da))[0], expected)


def test_irh_mip_weights_for_more_steps_follow_the_interval_rule():
    head = make("irh", irh_steps=3, rho_fix=0.9, step_weights="mip")
    raw = [1 / 0.45 ** 2, 1 / 0.45 ** 2, 1 / 0.1 ** 2]
    assert head.weights == pytest.approx([w / sum(raw) for w in raw])
    with pytest.raises(UsageError, match="step_weights"):
        make("irh", step_weights="harmonic")
    with pytest.raises(UsageError, match="rho_fix"):
        make("irh", irh_steps=2, rho_fix=0.0, step_weights="mip")


@pytest.mark.parametrize("name, overrides, passes", [
    ("ddpm", {"ddpm_train_steps": 20, "ddpm_infer_steps": 20}, 20),
    ("ddpm", {"ddpm_train_steps": 20, "ddpm_infer_steps": 5}, 5),
    ("ddpm", {"ddpm_train_steps": 20, "ddpm_infer_steps": 1}, 1),
    ("flow", {"flow_steps": 10}, 10),
    ("flow", {"flow_steps": 3}, 3),
    ("mlp", {}, 1),
])
def test_inference_step_options_set_the_number_of_passes(name, overrides, passes):
    head = perturbed(make(name, **overrides))
    calls = count_passes(head)
    cond, base, _ = fixed_batch()
    with torch.no_grad():
        out = head.sample(cond, base, generator=torch.Generator().manual_seed(0))
    assert out.shape == (B, H, D) and torch.isfinite(out).all()
    assert calls[0] == passes == head.passes_per_sample


@pytest.mark.parametrize("name", list(HEADS))
def test_samples_follow_the_generator_exactly_where_a_head_says_it_samples(name):
    """Evaluation plans each episode alone, with its own generator, for the heads whose `samples` is set."""
    head = perturbed(make(name, ddpm_train_steps=20, ddpm_infer_steps=20))
    cond, base, _ = fixed_batch()
    with torch.no_grad():
        a = head.sample(cond, base, generator=torch.Generator().manual_seed(0))
        b = head.sample(cond, base, generator=torch.Generator().manual_seed(0))
        c = head.sample(cond, base, generator=torch.Generator().manual_seed(1))
    torch.testing.assert_close(a, b)
    assert head.samples == (not torch.equal(a, c)) == (name in ("ddpm", "flow"))


def test_ddpm_rejects_more_inference_than_train_steps_and_records_the_residual_range():
    with pytest.raises(UsageError, match="ddpm_infer_steps"):
        make("ddpm", ddpm_train_steps=10, ddpm_infer_steps=11)
    head = make("ddpm")
    cond, base, residual = fixed_batch()
    head.eval().loss(cond, base, residual)
    assert torch.count_nonzero(head.residual_bound) == 0  # validation does not move it
    head.train().loss(cond, base, residual)
    torch.testing.assert_close(head.residual_bound, residual.abs().amax(dim=(0, 1)))
    assert "residual_bound" in head.state_dict()  # saved with the checkpoint


@pytest.mark.parametrize("reduction, scale", [("chunk", 8 * 3 / 2), ("mean", 1.0)])
def test_the_heads_loss_weighs_as_the_papers_chunk_sums(reduction, scale):
    """L = CE + lambda * refine, both summed over a chunk (the paper): per-element means times H*d/N."""
    from arpctl.config import RunConfig
    from arpctl.data.meta import DatasetMeta
    from arpctl.models.policy import ARPPolicy, SkillModel

    cfg = RunConfig()
    cfg.align.weight = 0.0
    cfg.tokenizer.horizon, cfg.tokenizer.downsample, cfg.tokenizer.width = 8, 4, 16   # N = 2 tokens
    cfg.tokenizer.conv_kernels, cfg.tokenizer.conv_strides = (3, 3), (2, 2)
    cfg.prior.dim, cfg.prior.layers, cfg.head.hidden = 16, 1, 16
    cfg.head.reduction = reduction
    meta = DatasetMeta(action_dim=3, state_dim=2, cameras=[], image_shape=[0, 0], tasks=["t"], fps=10.0,
                       action_low=[-1.0] * 3, action_high=[1.0] * 3, state_mean=[0.0, 0.0], state_std=[1.0, 1.0])
    torch.manual_seed(0)
    policy = ARPPolicy(cfg, meta, SkillModel(cfg, meta))
    batch = {"images": {}, "states": torch.randn(4, 1, 2), "actions": torch.rand(4, 8, 3) * 2 - 1,
             "action_is_pad": torch.zeros(4, 8, dtype=torch.bool), "task_index": torch.zeros(4, dtype=torch.long)}
    loss, logs = policy.loss(batch, refine_weight=0.5)
    assert logs["refine_loss"] > 0
    assert loss.item() == pytest.approx(logs["prior_loss"] + 0.5 * scale * logs["refine_loss"], rel=1e-5)


def test_a_config_written_before_the_reduction_option_keeps_per_element_means():
    from arpctl.config import HeadConfig
    assert HeadConfig.upgrade({"name": "irh"})["reduction"] == "mean"
    assert HeadConfig.upgrade({"name": "irh", "reduction": "chunk"})["reduction"] == "chunk"
    assert HeadConfig().reduction == "chunk"
    assert HeadConfig.upgrade({"name": "irh"})["base"] == "teacher"
    assert HeadConfig.upgrade({"name": "irh", "base": "mixed"})["base"] == "mixed"
    assert HeadConfig().base == "generated"
