import pytest
import torch

from arpctl.config import VisionConfig
from arpctl.util.errors import UsageError
from arpctl.models.observation import ObservationEncoder
from arpctl.models.vision import (Float32GroupNorm, ImageAugmentation, LearntKeypoints, Mish, VisionEncoder,
                                  pixel_coordinates)

SMALL = VisionConfig(channels=(8, 16), visual_dim=24, state_dim_hidden=16)


def images(*shape: int) -> torch.Tensor:
    return torch.randint(0, 256, (*shape, 3), dtype=torch.uint8)


def test_vision_encoder_shape_and_input_checks():
    torch.manual_seed(0)
    enc = VisionEncoder(SMALL, (32, 40))
    assert enc(images(5, 32, 40)).shape == (5, 24)
    with pytest.raises(UsageError, match=r"uint8 \(B, H, W, 3\)"):
        enc(images(5, 32, 40).permute(0, 3, 1, 2))       # channel-first is rejected
    with pytest.raises(UsageError, match="uint8"):
        enc(images(5, 32, 40).float())
    with pytest.raises(UsageError, match="32x40 pixels"):
        enc(images(5, 40, 32))


def test_augmentation_only_in_training_and_repeatable_with_a_seed():
    enc = VisionEncoder(SMALL, (32, 32))
    x = images(4, 32, 32)
    enc.eval()
    torch.testing.assert_close(enc(x), enc(x))
    enc.train()
    torch.manual_seed(1)
    a = enc(x)
    b = enc(x)
    torch.manual_seed(1)
    assert not torch.allclose(a, b)
    torch.testing.assert_close(enc(x), a)


def test_random_shift_is_a_translation_of_the_padded_image():
    aug = ImageAugmentation((64, 64), shift_pixels=4, color_jitter=0.0).train()
    assert aug.pad == 2                      # 4 px at 128 px, scaled to 64 px
    x = torch.rand(3, 3, 64, 64)
    torch.manual_seed(0)
    y = aug(x)
    padded = torch.nn.functional.pad(x, (2, 2, 2, 2), mode="replicate")
    for i in range(3):
        matches = [(dy, dx) for dy in range(5) for dx in range(5)
                   if torch.equal(y[i], padded[i, :, dy:dy + 64, dx:dx + 64])]
        assert len(matches) == 1
    assert torch.equal(aug.eval()(x), x)


def test_colour_jitter_stays_in_range_and_changes_the_image():
    aug = ImageAugmentation((32, 32), shift_pixels=0, color_jitter=0.3).train()
    x = torch.rand(8, 3, 32, 32)
    y = aug(x)
    assert y.min() >= 0 and y.max() <= 1 and not torch.allclose(x, y)
    # jitter is global per image: the ordering of pixel intensities survives (away from clamping)
    mid = (y[0] > 0.05) & (y[0] < 0.95)
    corr = torch.corrcoef(torch.stack([x[0][mid], y[0][mid]]))[0, 1]
    assert corr > 0.999


def test_learnt_keypoint_is_the_peak_of_its_map_once_sharp():
    kp = LearntKeypoints(channels=2, count=1)
    with torch.no_grad():
        kp.maps.weight.zero_()
        kp.maps.weight[0, 1] = 1.0           # the keypoint reads channel 1
        kp.maps.bias.zero_()
        kp.log_temperature.fill_(-5.0)        # sharp: the softmax is nearly one-hot
    x = torch.zeros(1, 2, 8, 8)
    x[0, 1, 2, 5] = 1.0                       # the peak at row 2, column 5
    x[0, 0, 6, 1] = 1.0                       # channel 0 is not read
    grid = torch.linspace(-1, 1, 8)
    torch.testing.assert_close(kp(x), torch.tensor([[grid[5], grid[2]]]), atol=1e-3, rtol=0)
    with torch.no_grad():
        kp.log_temperature.fill_(5.0)         # flat: every pixel alike, the centre
    torch.testing.assert_close(kp(x), torch.zeros(1, 2), atol=1e-2, rtol=0)


def test_learnt_keypoints_read_the_named_stage_and_train_their_temperature():
    cfg = VisionConfig(channels=(8, 16, 32), visual_dim=24, keypoints=5, keypoint_stage=0)
    enc = VisionEncoder(cfg, (32, 32))
    assert enc.keypoints.maps.in_channels == 8 and enc.out.in_features == 2 * 5 + 32
    enc(images(4, 32, 32)).square().mean().backward()
    assert enc.keypoints.log_temperature.grad is not None and enc.keypoints.log_temperature.grad != 0
    # keypoints=0 keeps the softmax over the read map's own features (what runs before it were built with)
    plain = VisionEncoder(VisionConfig(channels=(8, 16, 32), visual_dim=24, keypoint_stage=1), (32, 32))
    assert plain.out.in_features == 2 * 16 + 32


@pytest.mark.parametrize("keypoints, coords", [(0, False), (8, False), (0, True)])
def test_vision_encoder_learns_where_a_dot_is(keypoints, coords):
    torch.manual_seed(0)
    gen = torch.Generator().manual_seed(0)
    enc = VisionEncoder(VisionConfig(channels=(8, 16), visual_dim=2, shift_pixels=0, color_jitter=0.0,
                                     keypoints=keypoints, coord_channels=coords), (32, 32))
    opt = torch.optim.AdamW(enc.parameters(), lr=3e-3)

    def batch(n):
        pos = torch.rand(n, 2, generator=gen) * 26 + 3
        yy, xx = torch.meshgrid(torch.arange(32), torch.arange(32), indexing="ij")
        d2 = (yy[None] - pos[:, 1, None, None]) ** 2 + (xx[None] - pos[:, 0, None, None]) ** 2
        img = (255 * torch.exp(-d2 / 4.0)).to(torch.uint8)[..., None].expand(-1, -1, -1, 3).contiguous()
        return img, pos / 16 - 1

    val_img, val_pos = batch(64)
    baseline = (val_pos - val_pos.mean(0)).pow(2).mean()
    for _ in range(100):
        img, pos = batch(32)
        loss = (enc(img) - pos).pow(2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        assert (enc(val_img) - val_pos).pow(2).mean() < 0.05 * baseline


def test_observation_tokens_layout_and_visual_is_the_current_frame():
    torch.manual_seed(0)
    enc = ObservationEncoder(["front", "wrist"], (32, 32), state_dim=5, history=2, cfg=SMALL, dim=40).eval()
    imgs = {"front": images(3, 2, 32, 32), "wrist": images(3, 2, 32, 32)}
    states = torch.randn(3, 2, 5)
    feats = enc(imgs, states)
    assert enc.n_ctx == 2 * (2 + 1)
    assert feats.tokens.shape == (3, 6, 40) and feats.visual.shape == (3, 24)
    current = torch.stack([enc._encoder_for(c)(imgs[c][:, -1]) for c in ("front", "wrist")]).mean(0)
    torch.testing.assert_close(feats.visual, current)
    older = {c: v.clone() for c, v in imgs.items()}
    older["front"][:, 0] = 255 - older["front"][:, 0]
    changed = enc(older, states)
    torch.testing.assert_close(changed.visual, feats.visual)
    # only the first frame's front-camera token (index 0) moved; the state tokens did not
    moved = (changed.tokens - feats.tokens).abs().amax(dim=(0, 2))
    assert moved[0] > 0 and torch.all(moved[1:] == 0)


def test_state_dropout_zeroes_whole_samples_proprio_tokens_in_training_only():
    torch.manual_seed(0)
    cfg = VisionConfig(channels=(8, 16), visual_dim=24, state_dim_hidden=16, state_dropout=0.5,
                       shift_pixels=0, color_jitter=0.0)
    enc = ObservationEncoder(["cam"], (32, 32), state_dim=5, history=2, cfg=cfg, dim=16)
    imgs, states = {"cam": images(64, 2, 32, 32)}, torch.randn(64, 2, 5)
    raw = enc.proprio(states)  # (B, h, dim), before type and frame embeddings
    tokens = enc(imgs, states).tokens.view(64, 2, 2, 16)  # frames x [camera, proprio]
    proprio = tokens[:, :, 1] - enc.type_embed[1] - enc.frame_embed[:, 0]
    dropped = proprio.abs().amax(dim=(1, 2)) < 1e-6
    # a sample loses the state of every frame or of none, about half the samples
    kept = ~dropped
    torch.testing.assert_close(proprio[kept], raw[kept].detach())
    assert 16 <= int(dropped.sum()) <= 48
    # the camera tokens are untouched
    enc.eval()
    evaluated = enc(imgs, states).tokens.view(64, 2, 2, 16)
    torch.testing.assert_close(tokens[:, :, 0], evaluated[:, :, 0])
    # at evaluation every sample keeps its state
    torch.testing.assert_close(evaluated[:, :, 1] - enc.type_embed[1] - enc.frame_embed[:, 0], raw.detach())


def test_shared_versus_per_camera_cnns():
    shared = ObservationEncoder(["a", "b"], (32, 32), 0, 1, SMALL, dim=16)
    separate = ObservationEncoder(["a", "b"], (32, 32), 0, 1,
                                  VisionConfig(channels=(8, 16), visual_dim=24, shared_cameras=False), dim=16)
    assert len(shared.vision) == 1 and len(separate.vision) == 2
    assert separate._encoder_for("a") is not separate._encoder_for("b")


def test_state_only_and_camera_only():
    state_only = ObservationEncoder([], (32, 32), state_dim=4, history=3, cfg=SMALL, dim=16)
    feats = state_only({}, torch.randn(2, 3, 4))
    assert feats.tokens.shape == (2, 3, 16) and feats.visual.shape == (2, 0)
    camera_only = ObservationEncoder(["cam"], (32, 32), state_dim=0, history=1, cfg=SMALL, dim=16)
    feats = camera_only({"cam": images(2, 1, 32, 32)}, None)
    assert feats.tokens.shape == (2, 1, 16) and feats.visual.shape == (2, 24)
    with pytest.raises(UsageError, match="nothing to encode"):
        ObservationEncoder([], (32, 32), 0, 1, SMALL)


def test_observation_input_errors_name_the_camera_or_field():
    enc = ObservationEncoder(["front"], (32, 32), state_dim=5, history=2, cfg=SMALL, dim=16)
    with pytest.raises(UsageError, match="missing camera 'front'"):
        enc({"side": images(2, 2, 32, 32)}, torch.randn(2, 2, 5))
    with pytest.raises(UsageError, match=r"images\['front'\]"):
        enc({"front": images(2, 1, 32, 32)}, torch.randn(2, 2, 5))
    with pytest.raises(UsageError, match=r"states: expected \(2, 2, 5\)"):
        enc({"front": images(2, 2, 32, 32)}, torch.randn(2, 2, 4))


@pytest.mark.parametrize("activation, module", [("relu", torch.nn.ReLU), ("silu", torch.nn.SiLU),
                                                ("mish", Mish)])
def test_the_cnn_uses_the_configured_activation(activation, module):
    cfg = VisionConfig(channels=(8, 16), visual_dim=24, state_dim_hidden=16, activation=activation)
    enc = VisionEncoder(cfg, (32, 32))
    kinds = {type(m) for m in enc.stages.modules()} & {torch.nn.ReLU, torch.nn.SiLU, torch.nn.Mish, Mish}
    assert kinds == {module}


def test_mish_is_torchs_mish_in_value_and_gradient():
    x = torch.cat([torch.linspace(-30, 30, 601), torch.randn(1000) * 3]).requires_grad_(True)
    ours = Mish()(x)
    ours.backward(torch.ones_like(ours))
    ours_grad, x.grad = x.grad.clone(), None
    reference = torch.nn.functional.mish(x.double())
    reference.backward(torch.ones_like(reference))
    assert ours.dtype == torch.float32
    torch.testing.assert_close(ours.double(), reference.detach(), rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(ours_grad, x.grad, rtol=1e-5, atol=1e-6)


def test_groupnorm_and_mish_compute_in_float32_under_bf16_autocast():
    torch.manual_seed(0)
    norm = Float32GroupNorm(4, 8)
    stock = torch.nn.GroupNorm(4, 8)
    stock.load_state_dict(norm.state_dict())          # same parameters: old checkpoints load
    x = torch.randn(2, 8, 5, 5).bfloat16().requires_grad_(True)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        normed = norm(x)
        y = Mish()(normed)
        assert stock(x).dtype == torch.bfloat16        # what torch's own layer does under autocast
    assert normed.dtype == torch.float32 and y.dtype == torch.float32
    torch.testing.assert_close(norm(x), stock(x.float()))
    y.sum().backward()
    assert x.grad is not None and x.grad.dtype == torch.bfloat16


def test_pixel_coordinates_run_from_minus_one_to_one_across_the_image():
    grid = pixel_coordinates(torch.zeros(3, 5, 4, 6))
    assert grid.shape == (3, 2, 4, 6)
    assert torch.equal(grid[0, 0, 2], torch.linspace(-1, 1, 6))      # x along a row
    assert torch.equal(grid[1, 1, :, 3], torch.linspace(-1, 1, 4))   # y down a column


def test_coordinate_channels_join_the_image_at_the_first_conv():
    torch.manual_seed(0)
    x = images(2, 16, 20)
    for coords in (False, True):
        enc = VisionEncoder(VisionConfig(channels=(8, 16), coord_channels=coords), (16, 20)).train()
        seen = []
        enc.stages[0].down[0].register_forward_hook(lambda module, args, out: seen.append(args[0]))
        enc(x)
        assert seen[0].shape == (2, 5 if coords else 3, 16, 20)
        if coords:
            # after the random shift: coordinates say where a pixel is in the frame, not in the scene
            assert torch.equal(seen[0][:, 3:], pixel_coordinates(seen[0]))
