import dataclasses

import pytest

from arpctl.config import RunConfig, apply_override, from_dict, to_dict
from arpctl.util.errors import UsageError


def test_override_parses_types():
    cfg = RunConfig()
    apply_override(cfg, "tokenizer.width=256")
    apply_override(cfg, "tokenizer.fsq_levels=[7,5,5,5,5]")
    apply_override(cfg, "align.temperature=0.07")
    apply_override(cfg, "train.precision=bf16")
    apply_override(cfg, "head.name=flow")
    assert cfg.tokenizer.width == 256 and isinstance(cfg.tokenizer.width, int)
    assert cfg.tokenizer.fsq_levels == (7, 5, 5, 5, 5)
    assert cfg.align.temperature == pytest.approx(0.07)
    assert cfg.train.precision == "bf16"
    assert cfg.head.name == "flow"


@pytest.mark.parametrize("assignment", ["tokenizer.nope=1", "nosection.width=1", "tokenizer.width=abc",
                                        "train.bf16=3", "train.bf16=maybe", "width"])
def test_bad_override_names_the_key(assignment):
    with pytest.raises(UsageError, match="--set"):
        apply_override(RunConfig(), assignment)


def test_round_trip_through_dict():
    cfg = RunConfig()
    apply_override(cfg, "tokenizer.fsq_levels=[8,6,5]")
    back = from_dict(RunConfig, to_dict(cfg))
    assert back == cfg


@pytest.mark.parametrize("assignment, message", [
    ("tokenizer.fsq_levels=[8,1,5]", "fsq-levels"),
    ("tokenizer.horizon=30", "not divisible"),
    ("head.irh_steps=0", "irh-steps"),
    ("tokenizer.quantizer=pq", "quantizer"),
])
def test_validate_rejects_bad_options(assignment, message):
    cfg = RunConfig()
    apply_override(cfg, assignment)
    with pytest.raises(UsageError, match=message):
        cfg.validate()


@pytest.mark.parametrize("old, precision", [("false", "fp32"), ("true", "bf16"), ("auto", "auto")])
def test_the_old_bf16_key_still_sets_the_precision(old, precision):
    cfg = RunConfig()
    apply_override(cfg, f"train.bf16={old}")
    assert cfg.train.precision == precision


@pytest.mark.parametrize("stored, precision", [(True, "auto"), (False, "fp32")])
def test_configs_written_before_precision_still_load(stored, precision):
    # runs before train.precision wrote train.bf16; true was everyone's default, so it reads as auto
    doc = to_dict(RunConfig())
    del doc["train"]["precision"]
    doc["train"]["bf16"] = stored
    assert from_dict(RunConfig, doc).train.precision == precision


def test_a_bad_precision_is_a_usage_error():
    cfg = RunConfig()
    apply_override(cfg, "train.precision=fp8")
    with pytest.raises(UsageError, match="--precision"):
        cfg.validate()


def test_presets_set_named_sizes_and_record_their_name():
    from arpctl.config import PRESETS, apply_preset

    cfg = RunConfig()
    apply_preset(cfg, "quest")
    assert (cfg.preset, cfg.tokenizer.width, cfg.tokenizer.decoder_layers) == ("quest", 256, 4)
    assert (cfg.prior.dim, cfg.prior.layers, cfg.prior.heads, cfg.train.lr) == (384, 6, 6, 1e-4)
    assert from_dict(RunConfig, to_dict(cfg)) == cfg
    cpu = RunConfig()
    apply_preset(cpu, "cpu")
    assert cpu == RunConfig()
    # the paper gives no sizes of its own and builds on QueST: the same model, under its own name
    paper = RunConfig()
    apply_preset(paper, "paper")
    assert paper.preset == "paper" and dataclasses.replace(paper, preset="quest") == cfg
    assert set(PRESETS) == {"cpu", "quest", "paper"}
    with pytest.raises(UsageError, match="--preset"):
        apply_preset(RunConfig(), "huge")


def test_configs_written_before_the_vision_activation_load_as_mish():
    # a run trained with the Mish CNN must rebuild that CNN, whatever the default becomes
    doc = to_dict(RunConfig())
    del doc["vision"]["activation"]
    assert from_dict(RunConfig, doc).vision.activation == "mish"
    cfg = RunConfig()
    cfg.vision.activation = "relu"
    assert from_dict(RunConfig, to_dict(cfg)).vision.activation == "relu"


def test_configs_written_before_state_dropout_resume_without_it():
    doc = to_dict(RunConfig())
    del doc["vision"]["state_dropout"]
    assert from_dict(RunConfig, doc).vision.state_dropout == 0.0
    cfg = RunConfig()
    cfg.vision.state_dropout = 0.25
    assert from_dict(RunConfig, to_dict(cfg)).vision.state_dropout == 0.25


def test_configs_written_before_a_stage_two_weight_decay_give_stage_two_the_shared_one():
    # both stages used train.weight_decay until Stage II had its own: an old run resumes with it
    cfg = RunConfig()
    cfg.train.weight_decay = 0.03
    doc = to_dict(cfg)
    del doc["train"]["policy_weight_decay"]
    assert from_dict(RunConfig, doc).train.policy_weight_decay == 0.03
    cfg.train.policy_weight_decay = 0.5
    loaded = from_dict(RunConfig, to_dict(cfg)).train
    assert (loaded.weight_decay, loaded.policy_weight_decay) == (0.03, 0.5)


def test_configs_written_before_learnt_keypoints_rebuild_the_softmax_over_features():
    doc = to_dict(RunConfig())
    del doc["vision"]["keypoints"], doc["vision"]["keypoint_stage"]
    vision = from_dict(RunConfig, doc).vision
    assert (vision.keypoints, vision.keypoint_stage) == (0, -1)
    cfg = RunConfig()
    cfg.vision.keypoints, cfg.vision.keypoint_stage = 16, 2
    vision = from_dict(RunConfig, to_dict(cfg)).vision
    assert (vision.keypoints, vision.keypoint_stage) == (16, 2)


def test_configs_written_before_coordinate_channels_load_without_them():
    doc = to_dict(RunConfig())
    del doc["vision"]["coord_channels"]
    assert from_dict(RunConfig, doc).vision.coord_channels is False
    cfg = RunConfig()
    cfg.vision.coord_channels = True
    assert from_dict(RunConfig, to_dict(cfg)).vision.coord_channels is True


def test_keypoint_stage_outside_the_cnn_names_the_field_and_the_range():
    cfg = RunConfig()
    cfg.vision.keypoint_stage = len(cfg.vision.channels)
    with pytest.raises(UsageError, match=r"vision\.keypoint_stage.*expected a stage index in \[-4, 3\], got 4"):
        cfg.vision.validate()
    cfg.vision.keypoint_stage, cfg.vision.keypoints = -1, -2
    with pytest.raises(UsageError, match=r"vision\.keypoints"):
        cfg.vision.validate()


def test_configs_written_before_bc_dropout_give_bc_the_dropout_it_trained_with():
    # BC's transformer used prior.dropout until it had its own; an old run must rebuild that network
    doc = to_dict(RunConfig())
    del doc["prior"]["bc_dropout"]
    doc["prior"]["dropout"] = 0.25
    old = from_dict(RunConfig, doc)
    assert old.prior.bc_dropout == 0.25 and old.prior.dropout == 0.25
    assert from_dict(RunConfig, to_dict(RunConfig())).prior.bc_dropout == RunConfig().prior.bc_dropout


def test_configs_written_before_code_smoothing_load_with_one_hot_targets_and_argmax_codes():
    doc = to_dict(RunConfig())
    del doc["prior"]["code_smoothing"], doc["prior"]["decode"]
    old = from_dict(RunConfig, doc).prior
    assert (old.code_smoothing, old.decode) == (0.0, "argmax")
    assert (RunConfig().prior.code_smoothing, RunConfig().prior.decode) == (0.5, "expected")
    cfg = RunConfig()
    cfg.prior.code_smoothing, cfg.prior.decode = 0.25, "argmax"
    kept = from_dict(RunConfig, to_dict(cfg)).prior
    assert (kept.code_smoothing, kept.decode) == (0.25, "argmax")


def test_the_quest_preset_keeps_quests_one_hot_prior():
    from arpctl.config import apply_preset

    cfg = RunConfig()
    apply_preset(cfg, "quest")
    assert (cfg.prior.code_smoothing, cfg.prior.decode) == (0.0, "argmax")


def test_bc_builds_its_transformer_with_its_own_dropout():
    from arpctl.data.meta import DatasetMeta
    from arpctl.models.bc import BCPolicy

    meta = DatasetMeta(action_dim=4, state_dim=2, cameras=["cam"], image_shape=[16, 16], tasks=["t"], fps=10.0,
                       action_low=[-1.0] * 4, action_high=[1.0] * 4, state_mean=[0.0] * 2, state_std=[1.0] * 2)
    cfg = RunConfig()
    cfg.prior.dropout, cfg.prior.bc_dropout = 0.3, 0.05
    assert {block.attn.dropout for block in BCPolicy(cfg, meta).blocks} == {0.05}


def test_configs_written_before_the_weight_average_resume_without_it():
    cfg = RunConfig()
    cfg.train.policy_ema = 0.99
    doc = to_dict(cfg)
    assert from_dict(RunConfig, doc).train.policy_ema == 0.99
    del doc["train"]["policy_ema"]
    assert from_dict(RunConfig, doc).train.policy_ema == 0.0
