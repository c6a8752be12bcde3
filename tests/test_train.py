"""`arpctl train` end to end on real scripted Meta-World demos, with tiny networks."""

import json

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from arpctl.cli import main
from arpctl.data.episode import Episode
from arpctl.data.lerobot import write_dataset
from mw_fixtures import TINY, collect_demos


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    return collect_demos(tmp_path_factory.mktemp("train"))


def train(dataset, out, *extra) -> int:
    return main(["train", str(dataset), "--out", str(out), *TINY, *extra])


def metrics(run, stage):
    lines = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    return [m for m in lines if m["stage"] == stage]


def weights(path):
    return load_file(str(path / "model.safetensors"))


def assert_same_weights(a, b):
    wa, wb = weights(a), weights(b)
    assert wa.keys() == wb.keys()
    for key in wa:
        assert np.array_equal(wa[key].numpy(), wb[key].numpy()), key


def test_tokenizer_learns_and_alignment_retrieves(demos, tmp_path):
    run = tmp_path / "run"
    assert train(demos, run, "--stage", "tokenizer", "--tokenizer-epochs", "12", "--steps-per-epoch", "8",
                 "--lr", "3e-3") == 0
    history = metrics(run, "tokenizer")
    last = history[-1]
    # reconstruction on the held-out episode is far better than predicting the mean action
    assert last["val/recon_l1"] < 0.5 * last["val/mean_action_l1"]
    assert last["val/recon_l1"] < history[0]["val/recon_l1"]
    # in-batch retrieval (action latent -> its image) beats chance (1 / batch of 16) clearly
    assert np.mean([m["train/retrieval_top1"] for m in history[-3:]]) > 2 / 16
    assert (run / "tokenizer" / "state.json").is_file() and not (run / "policy").exists()


@pytest.mark.parametrize("quantizer", ["fsq", "vq", "lfq"])
@pytest.mark.parametrize("decoder", ["state-independent", "obs-cond"])
@pytest.mark.parametrize("align", ["0", "1"])
def test_every_stage_one_variant_trains(demos, tmp_path, quantizer, decoder, align):
    run = tmp_path / "run"
    assert train(demos, run, "--stage", "tokenizer", "--tokenizer-epochs", "2", "--steps-per-epoch", "2",
                 "--quantizer", quantizer, "--decoder", decoder, "--align-weight", align, "--json") == 0
    last = metrics(run, "tokenizer")[-1]
    assert np.isfinite(last["train/loss"]) and 0 < last["val/quant_usage"] <= 1
    assert ("train/retrieval_top1" in last) == (align == "1")


def test_same_seed_same_weights_and_resume_is_exact(demos, tmp_path, monkeypatch):
    opts = ["--tokenizer-epochs", "2", "--policy-epochs", "3", "--steps-per-epoch", "3"]
    assert train(demos, tmp_path / "a", *opts) == 0
    assert train(demos, tmp_path / "b", *opts) == 0
    for stage in ("tokenizer", "policy"):
        assert_same_weights(tmp_path / "a" / stage, tmp_path / "b" / stage)

    # interrupt a third run in the middle of its second policy epoch, then resume it
    import arpctl.train.loop as training

    real, calls = training.to_tensors, {"n": 0}

    def interrupt_after_some_batches(batch):
        calls["n"] += 1
        if calls["n"] == 2 * 3 + 2 + 3 + 2:  # tokenizer (2 x 3 steps + 2 val batches) + 1 policy epoch + 2
            raise KeyboardInterrupt
        return real(batch)

    monkeypatch.setattr(training, "to_tensors", interrupt_after_some_batches)
    assert train(demos, tmp_path / "c", *opts) == 130
    state = json.loads((tmp_path / "c" / "policy" / "state.json").read_text())
    assert state["epoch"] == 1 and not state["done"]
    monkeypatch.setattr(training, "to_tensors", real)
    assert train(demos, tmp_path / "c", *opts, "--resume") == 0
    for stage in ("tokenizer", "policy"):
        assert_same_weights(tmp_path / "a" / stage, tmp_path / "c" / stage)
    assert [m["epoch"] for m in metrics(tmp_path / "c", "policy")] == [1, 2, 3]


@pytest.fixture(scope="module")
def tokenizer_run(demos, tmp_path_factory):
    run = tmp_path_factory.mktemp("tok") / "tok"
    assert train(demos, run, "--stage", "tokenizer", "--tokenizer-epochs", "2", "--steps-per-epoch", "3") == 0
    return run


@pytest.mark.parametrize("head", ["none", "mlp", "irh", "ddpm", "flow"])
def test_every_head_trains_on_a_shared_tokenizer(demos, tokenizer_run, tmp_path, head, capsys):
    run = tmp_path / head
    assert train(demos, run, "--stage", "policy", "--tokenizer-from", str(tokenizer_run), "--head", head,
                 "--tokenizer-epochs", "2", "--steps-per-epoch", "3", "--policy-epochs", "2",
                 "--lambda-t0", "0") == 0
    assert_same_weights(tokenizer_run / "tokenizer", run / "tokenizer")
    # its Stage I epochs come along, marked as another run's (their time is not this run's)
    assert [r.get("copied_from") for r in metrics(run, "tokenizer")] == [str(tokenizer_run)] * 2
    last = metrics(run, "policy")[-1]
    assert np.isfinite(last["train/prior_ce"]) and 0 <= last["val/token_acc"] <= 1
    capsys.readouterr()
    assert main(["eval", str(run), "--dataset", str(demos)]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["samples"] > 0 and np.isfinite(report["refined_l1"])
    if head == "none":
        assert report["refined_l1"] == pytest.approx(report["base_l1"])


def test_policy_on_top_of_own_tokenizer_and_mismatched_stage_one(demos, tokenizer_run, tmp_path):
    run = tmp_path / "run"
    common = ["--tokenizer-epochs", "2", "--steps-per-epoch", "3"]
    assert train(demos, run, "--stage", "tokenizer", *common) == 0
    assert train(demos, run, "--stage", "policy", *common, "--policy-epochs", "1", "--head", "mlp") == 0
    assert json.loads((run / "config.json").read_text())["config"]["head"]["name"] == "mlp"
    # Stage I options that differ from the tokenizer being reused are refused
    assert train(demos, tmp_path / "other", "--stage", "policy", "--tokenizer-from", str(tokenizer_run),
                 "--quantizer", "vq", *common) == 2


@pytest.mark.parametrize("options, code, message", [
    (["--fsq-levels", "8,1,5"], 2, "fsq-levels"),
    (["--horizon", "30"], 2, "divisible"),
    (["--execute-steps", "64"], 2, "execute-steps"),
])
def test_bad_options_fail_before_training(demos, tmp_path, capsys, options, code, message):
    assert train(demos, tmp_path / "run", *options) == code
    assert message in capsys.readouterr().err
    assert not (tmp_path / "run").exists()


def _dataset_without_images(root, action_dim):
    episode = Episode(actions=np.zeros((40, action_dim)), states=np.zeros((40, 2)), images={}, task="t")
    write_dataset([episode, episode], root, fps=10, robot_type="x", provenance={})
    return root


def test_alignment_needs_images(tmp_path, capsys):
    ds = _dataset_without_images(tmp_path / "noimg", 4)
    assert train(ds, tmp_path / "run") == 2
    assert "no camera images" in capsys.readouterr().err
    assert train(ds, tmp_path / "run", "--align-weight", "0", "--tokenizer-epochs", "1", "--policy-epochs", "1",
                 "--steps-per-epoch", "1", "--val-episodes", "0") == 0


def test_existing_run_and_action_dim_mismatch(demos, tmp_path, capsys):
    run = tmp_path / "run"
    assert train(demos, run, "--stage", "tokenizer", "--tokenizer-epochs", "1", "--steps-per-epoch", "1") == 0
    assert train(demos, run, "--stage", "tokenizer", "--tokenizer-epochs", "1") == 1
    assert "--resume" in capsys.readouterr().err
    other = _dataset_without_images(tmp_path / "3d", 3)
    assert train(other, run, "--resume", "--align-weight", "0") == 1
    assert "action dimension 3" in capsys.readouterr().err
    assert train(demos, run, "--resume", "--quantizer", "vq") == 2
    assert "quantizer" in capsys.readouterr().err


def test_state_normaliser_floors_a_nearly_constant_state():
    from arpctl.data.meta import DatasetMeta
    from arpctl.models.policy import STATE_STD_FLOOR, Normalizer

    meta = DatasetMeta(action_dim=1, state_dim=2, cameras=[], image_shape=[0, 0], tasks=["t"], fps=10.0,
                       action_low=[-1.0], action_high=[1.0], state_mean=[0.0, 0.5], state_std=[0.2, 1e-4])
    norm = Normalizer(meta)
    jitter = torch.tensor([[0.0, 0.5 + 1e-4]])
    # the moving dimension is standardised; the near-constant one's jitter is not blown up 10,000x
    assert norm.states(torch.tensor([[0.2, 0.5]]))[0, 0].item() == pytest.approx(1.0)
    assert norm.states(jitter)[0, 1].item() == pytest.approx(1e-4 / STATE_STD_FLOOR, rel=1e-2)


def test_bc_baseline_trains_without_a_tokenizer_and_evaluates_offline(demos, tmp_path, capsys):
    run = tmp_path / "bc"
    assert train(demos, run, "--policy", "bc", "--policy-epochs", "10", "--steps-per-epoch", "4",
                 "--policy-lr", "3e-3", "--json") == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["config"]["policy"] == "bc" and "tokenizer" not in summary["stages"]
    assert not (run / "tokenizer").exists() and (run / "policy" / "state.json").is_file()
    history = metrics(run, "policy")
    assert len(history) == 10 and not metrics(run, "tokenizer")
    # it learns: the regression error falls, and held-out chunks beat the untrained start
    assert history[-1]["train/action_l1"] < 0.85 * history[0]["train/action_l1"]
    assert history[-1]["val/refined_l1"] < history[0]["val/refined_l1"]
    assert main(["eval", str(run), "--dataset", str(demos)]) == 0
    offline = json.loads(capsys.readouterr().out)
    assert offline["refined_l1"] == pytest.approx(history[-1]["val/refined_l1"], rel=1e-4)


@pytest.mark.parametrize("extra", [["--stage", "tokenizer"], ["--tokenizer-from", "elsewhere"]])
def test_bc_baseline_refuses_tokenizer_options(demos, tmp_path, capsys, extra):
    assert train(demos, tmp_path / "bc", "--policy", "bc", *extra) == 2
    assert "--policy bc" in capsys.readouterr().err
    assert not (tmp_path / "bc").exists()


def test_head_base_generated_refines_what_inference_decodes(demos, tmp_path):
    """With head.base=generated the head trains on the chunk decoded from greedy generation."""
    from arpctl.train.run_folder import load_policy, read_run_config

    run = tmp_path / "arp"
    assert train(demos, run, "--tokenizer-epochs", "1", "--policy-epochs", "1", "--steps-per-epoch", "1",
                 "--head-base", "generated") == 0
    cfg, meta, _ = read_run_config(run)
    assert cfg.head.base == "generated"
    policy = load_policy(run, cfg, meta)
    context = torch.randn(5, 3, cfg.prior.dim)
    teacher = torch.zeros(5, policy.tokenizer.num_tokens, dtype=torch.long)
    teacher_logits = torch.zeros(5, policy.tokenizer.num_tokens, policy.tokenizer.codebook_size)
    greedy, _, greedy_logits = policy.prior.generate_with_logits(context, temperature=0.0)
    tokens, logits = policy._base_tokens(context, teacher, teacher_logits)
    assert torch.equal(tokens, greedy) and torch.equal(logits, greedy_logits)
    policy.cfg.head.base = "teacher"
    tokens, logits = policy._base_tokens(context, teacher, teacher_logits)
    assert torch.equal(tokens, teacher) and logits is teacher_logits
    # with no head nothing learns from the base, so no generation is run for it
    from arpctl.heads import build_head

    policy.cfg.head.base = "generated"
    policy.head = build_head("none", cfg.prior.dim, cfg.tokenizer.horizon, meta.action_dim, cfg.head)
    tokens, logits = policy._base_tokens(context, teacher, teacher_logits)
    assert torch.equal(tokens, teacher) and logits is teacher_logits


def test_token_noise_replaces_that_fraction_of_the_heads_base_tokens_with_near_misses(demos, tmp_path):
    from arpctl.train.run_folder import load_policy, read_run_config

    run = tmp_path / "arp"
    assert train(demos, run, "--tokenizer-epochs", "1", "--policy-epochs", "1", "--steps-per-epoch", "1",
                 "--token-noise", "0.3") == 0
    cfg, meta, _ = read_run_config(run)
    assert cfg.head.token_noise == 0.3
    policy = load_policy(run, cfg, meta)
    tokens = torch.randint(0, policy.tokenizer.codebook_size, (400, policy.tokenizer.num_tokens))
    torch.manual_seed(0)
    noisy = policy._noisy(tokens)
    changed = noisy != tokens
    assert 0.25 < changed.float().mean() < 0.35
    # every changed token is one level away in one FSQ dimension
    q = policy.tokenizer.quantizer
    step = (q.decode_indices(noisy) - q.decode_indices(tokens)) * q.half_width
    assert bool(((step.abs() > 1e-6).sum(-1) == changed.long()).all())
    policy.cfg.head.token_noise = 0.0
    assert torch.equal(policy._noisy(tokens), tokens)


def test_a_collapsed_codebook_is_reported(demos, tmp_path, caplog):
    import logging

    # lr 0.3 saturates FSQ's tanh at once: every chunk gets one code
    with caplog.at_level(logging.WARNING, logger="arpctl"):
        assert train(demos, tmp_path / "run", "--stage", "tokenizer", "--tokenizer-epochs", "5",
                     "--steps-per-epoch", "2", "--lr", "0.3", "--align-weight", "0") == 0
    last = metrics(tmp_path / "run", "tokenizer")[-1]
    assert last["val/quant_perplexity"] < 1.5
    assert "codebook collapsed" in caplog.text


@pytest.mark.parametrize("epoch, epochs, perplexity, warned", [
    (1, 2, 1.0, True),      # a 2-epoch Stage I is checked after its last epoch
    (0, 2, 1.0, False),     # ... not before
    (4, 100, 1.0, True),    # a long one after the 5th
    (9, 100, 1.0, False),   # once
    (4, 100, 30.0, False),  # a healthy codebook is not reported
])
def test_the_collapse_check_runs_once_even_in_a_short_stage_one(caplog, epoch, epochs, perplexity, warned):
    import logging

    from arpctl.train.loop import warn_if_collapsed

    with caplog.at_level(logging.WARNING, logger="arpctl"):
        warn_if_collapsed(epoch, {"quant_perplexity": perplexity}, 1e-3, epochs)
    assert ("codebook collapsed" in caplog.text) == warned


def test_preset_is_written_into_the_config_and_flags_override_it(demos, tmp_path, capsys):
    run = tmp_path / "quest"
    assert train(demos, run, "--preset", "quest", "--set", "prior.layers=2", "--stage", "tokenizer",
                 "--tokenizer-epochs", "1", "--steps-per-epoch", "1", "--batch-size", "4", "--align-weight", "0") == 0
    cfg = json.loads((run / "config.json").read_text())["config"]
    # TINY's --set (tokenizer.width=32, ...) and this one win over the preset; the rest is QueST's
    assert cfg["preset"] == "quest" and cfg["tokenizer"]["width"] == 32 and cfg["prior"]["layers"] == 2
    assert cfg["prior"]["heads"] == 2 and cfg["vision"]["channels"] == [8, 16]
    assert cfg["train"]["lr"] == 1e-4 and cfg["train"]["batch_size"] == 4 and cfg["tokenizer"]["dropout"] == 0.1
    capsys.readouterr()
    assert train(demos, run, "--preset", "paper", "--stage", "tokenizer", "--resume") == 2
    assert "--preset paper: the run was made with --preset quest" in capsys.readouterr().err


def test_each_stage_trains_with_its_own_weight_decay(demos, tmp_path):
    run = tmp_path / "decay"
    assert train(demos, run, "--tokenizer-epochs", "1", "--policy-epochs", "1", "--steps-per-epoch", "1",
                 "--set", "train.weight_decay=0.02", "--policy-weight-decay", "0.3") == 0

    def decays(stage):
        groups = json.loads((run / stage / "state.json").read_text())["optimizer"]["param_groups"]
        return {g["weight_decay"] for g in groups}

    assert decays("tokenizer") == {0.02} and decays("policy") == {0.3}


def test_cuda_asked_for_without_one_is_a_one_line_error(demos, tmp_path, capsys):
    import torch

    if torch.cuda.is_available():
        pytest.skip("this machine has CUDA")
    assert train(demos, tmp_path / "run", "--device", "cuda") == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--device cuda: CUDA is not available" in err[0]
    assert not (tmp_path / "run").exists()
    assert main(["eval", str(tmp_path / "missing"), "--device", "cuda"]) == 1
    assert "CUDA is not available" in capsys.readouterr().err
    assert train(demos, tmp_path / "run", "--device", "tpu") == 2


def test_executed_l1_scores_only_the_actions_acted_on():
    from arpctl.models.policy import executed_l1, masked_l1

    target = torch.zeros(2, 8, 4)
    pred = target.clone()
    pred[:, 4:] = 1.0                      # wrong only after the first 4 actions
    pred[1, 2, 0] = 0.4                    # and by 0.4 in one executed action of one chunk
    is_pad = torch.zeros(2, 8, dtype=torch.bool)
    assert executed_l1(pred, target, is_pad, 4) == pytest.approx(0.4 / (2 * 4 * 4))
    assert masked_l1(pred, target, is_pad).item() > 0.4
    is_pad[1, 2] = True                    # padding is not scored
    assert executed_l1(pred, target, is_pad, 4) == 0.0


def test_offline_metrics_weigh_each_batch_by_its_size():
    from arpctl.train.loop import evaluate_in_batches

    class Samples:
        def batch(self, ids):
            return {"images": {}, "value": np.asarray(ids, dtype=np.float32)}

    ids = np.arange(5)   # batches of 4 and 1: the per-sample mean is 2, the mean of batch means 2.75
    logs = evaluate_in_batches(lambda b: {"value": b["value"].mean().item()}, Samples(), ids, 4)
    assert logs["value"] == pytest.approx(2.0)


def test_a_metaworld_dataset_collected_before_the_settled_reset_is_named(demos, tmp_path, caplog):
    import logging
    import shutil

    from arpctl.data.lerobot import PROVENANCE_PATH
    from arpctl.sources.metaworld import SETTLED_RESET

    one_stage = ("--stage", "tokenizer", "--tokenizer-epochs", "1", "--steps-per-epoch", "1")
    assert json.loads((demos / PROVENANCE_PATH).read_text())[SETTLED_RESET] is True
    with caplog.at_level(logging.WARNING, logger="arpctl"):
        assert train(demos, tmp_path / "now", *one_stage) == 0
    assert "collect it again" not in caplog.text
    old = tmp_path / "old"
    shutil.copytree(demos, old)
    provenance = json.loads((old / PROVENANCE_PATH).read_text())
    del provenance[SETTLED_RESET]
    (old / PROVENANCE_PATH).write_text(json.dumps(provenance))
    with caplog.at_level(logging.WARNING, logger="arpctl"):
        assert train(old, tmp_path / "then", *one_stage) == 0
    assert f"{old}: collected before" in caplog.text and "collect it again" in caplog.text


def test_code_smoothing_and_expected_decoding_train_and_decode_what_they_say(demos, tmp_path):
    """prior.code_smoothing trains the prior on smoothed targets (its logged CE stays the one-hot one);
    prior.decode=expected decodes each token's expected code, at inference and for the head's base."""
    import torch.nn.functional as F

    from arpctl.models.prior import expected_codes, smoothed_code_targets
    from arpctl.train.run_folder import load_policy, read_run_config

    run = tmp_path / "arp"
    assert train(demos, run, "--tokenizer-epochs", "1", "--policy-epochs", "1", "--steps-per-epoch", "1",
                 "--set", "prior.code_smoothing=0.5", "--set", "prior.decode=expected") == 0
    cfg, meta, _ = read_run_config(run)
    assert (cfg.prior.code_smoothing, cfg.prior.decode) == (0.5, "expected")
    policy = load_policy(run, cfg, meta).eval()
    batch = policy._dummy_batch(3)
    out = policy.predict(batch, greedy=True)
    _, _, logits = policy.prior.generate_with_logits(policy.context(batch), temperature=0.0)
    table = policy.tokenizer.quantizer.code_table()
    torch.testing.assert_close(out["base"], policy.tokenizer.decoder(expected_codes(logits, table), None).float())
    assert not torch.allclose(out["base"], policy.tokenizer.decode_indices(out["tokens"]).float())

    torch.manual_seed(0)
    batch["actions"] = torch.rand(3, cfg.tokenizer.horizon, meta.action_dim) * 2 - 1
    batch["action_is_pad"] = torch.zeros(3, cfg.tokenizer.horizon, dtype=torch.bool)
    target = policy.tokenizer.tokenize(policy.normalizer.actions(batch["actions"]))
    logits, _ = policy.prior(policy.context(batch), target)
    one_hot = F.cross_entropy(logits.float().flatten(0, 1), target.flatten()).detach()
    q = smoothed_code_targets(policy.tokenizer.quantizer.neighbour_grid(), target, 0.5)
    smoothed = -(q * torch.log_softmax(logits.float(), dim=-1)).sum(-1).mean().detach()
    _, logs = policy.loss(batch, refine_weight=1.0)
    torch.testing.assert_close(torch.tensor(logs["prior_ce"]), one_hot, atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(torch.tensor(logs["prior_loss"]), smoothed, atol=1e-4, rtol=1e-4)
    assert not torch.isclose(smoothed, one_hot)
    policy.cfg.prior.code_smoothing = 0.0
    _, logs = policy.loss(batch, refine_weight=1.0)
    torch.testing.assert_close(torch.tensor(logs["prior_loss"]), one_hot, atol=1e-4, rtol=1e-4)


def _camera_weights(stage_folder):
    return {k: v for k, v in weights(stage_folder).items() if k.startswith("obs_encoder.") and ".vision." in k}


@pytest.mark.parametrize("freeze", [True, False])
def test_freeze_vision_keeps_stage_ones_aligned_camera_encoder(demos, tokenizer_run, tmp_path, freeze):
    run = tmp_path / "run"
    assert train(demos, run, "--stage", "policy", "--tokenizer-from", str(tokenizer_run),
                 "--tokenizer-epochs", "2", "--steps-per-epoch", "3", "--policy-epochs", "2",
                 *(["--freeze-vision"] if freeze else [])) == 0
    aligned, trained = _camera_weights(tokenizer_run / "tokenizer"), _camera_weights(run / "policy")
    assert aligned and aligned.keys() == trained.keys()
    # Stage II starts from the aligned encoder either way; only a frozen one ends where it started
    same = [torch.equal(aligned[k], trained[k]) for k in aligned]
    assert all(same) if freeze else not all(same)


@pytest.mark.parametrize("options, message", [
    (["--align-weight", "0"], "train.freeze_vision"),
    (["--policy", "bc"], "--policy bc"),
])
def test_freeze_vision_without_a_stage_one_camera_encoder_is_refused(demos, tmp_path, capsys, options, message):
    assert train(demos, tmp_path / "run", "--freeze-vision", *options) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "run").exists()
