"""Data-parallel training: 2 gloo ranks on the CPU follow the 1-rank loss curve at the same global batch."""

import json
import os
from pathlib import Path

import pytest
from safetensors.torch import load_file

import arpctl
from arpctl.cli import main
from arpctl.commands.train import without_nproc
from mw_fixtures import TINY, collect_demos

# no random draws that depend on the shard size: no augmentation, no dropout, a deterministic head
EXACT = ["--set", "vision.shift_pixels=0", "--set", "vision.color_jitter=0", "--set", "prior.dropout=0",
         "--head", "mlp", "--tokenizer-epochs", "3", "--policy-epochs", "2", "--steps-per-epoch", "2",
         "--device", "cpu", "--precision", "fp32"]


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    return collect_demos(tmp_path_factory.mktemp("ddp"))


@pytest.fixture
def workers_import_this_checkout(monkeypatch):
    root = str(Path(arpctl.__file__).resolve().parents[1])
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join(filter(None, [root, os.environ.get("PYTHONPATH")])))


def records(run):
    return [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]


def test_two_gloo_ranks_follow_the_one_rank_loss_curve(demos, tmp_path, workers_import_this_checkout):
    # TINY's global batch is 16: one process takes all 16, each of two ranks 8 of them
    assert main(["train", str(demos), "--out", str(tmp_path / "one"), *TINY, *EXACT]) == 0
    assert main(["train", str(demos), "--out", str(tmp_path / "two"), *TINY, *EXACT, "--nproc", "2"]) == 0
    one, two = records(tmp_path / "one"), records(tmp_path / "two")
    # rank 0 alone wrote: one record per epoch, not one per rank
    assert [(r["stage"], r["epoch"]) for r in two] == [(r["stage"], r["epoch"]) for r in one] == \
        [("tokenizer", 1), ("tokenizer", 2), ("tokenizer", 3), ("policy", 1), ("policy", 2)]
    for a, b in zip(one, two):
        # the alignment loss (in-batch negatives from both ranks) and the padded L1 included
        for key in ("train/loss", "train/recon_l1", "train/align_loss", "train/prior_ce", "val/recon_l1"):
            if key in a:
                assert b[key] == pytest.approx(a[key], rel=1e-4, abs=1e-6), (a["stage"], a["epoch"], key)
    # (not the weights: a conv bias before GroupNorm has a gradient of rounding noise, which Adam
    # turns into full-size steps, so such weights differ while every loss agrees)
    state = json.loads((tmp_path / "two" / "policy" / "state.json").read_text())
    assert state["world_size"] == 2
    assert set(load_file(str(tmp_path / "two" / "policy" / "rng.safetensors"))) == {"torch.rank0", "torch.rank1"}
    # a run interrupted at 2 processes resumes at 2, not at another count
    path = tmp_path / "two" / "policy" / "state.json"
    path.write_text(json.dumps({**state, "done": False, "epoch": 1}))
    assert main(["train", str(demos), "--out", str(tmp_path / "two"), *TINY, *EXACT, "--resume"]) == 2


def test_the_global_batch_must_divide_over_the_ranks(demos, tmp_path, workers_import_this_checkout, capfd):
    assert main(["train", str(demos), "--out", str(tmp_path / "run"), *TINY, "--batch-size", "15",
                 "--stage", "tokenizer", "--tokenizer-epochs", "1", "--steps-per-epoch", "1",
                 "--device", "cpu", "--nproc", "2"]) != 0
    assert "divide evenly over 2 processes" in capfd.readouterr().err


def test_nproc_is_dropped_from_the_relaunched_command():
    assert without_nproc(["train", "d", "--nproc", "2", "--out", "r", "--nproc=3"]) == ["train", "d", "--out", "r"]


def test_a_vq_codebook_follows_rank_0(demos, tmp_path, workers_import_this_checkout):
    # the EMA codebook is a buffer that learns from each rank's slice: it is broadcast after every step
    run = tmp_path / "vq"
    assert main(["train", str(demos), "--out", str(run), *TINY, "--quantizer", "vq", "--stage", "tokenizer",
                 "--tokenizer-epochs", "2", "--steps-per-epoch", "2", "--device", "cpu", "--nproc", "2"]) == 0
    assert [r["epoch"] for r in records(run)] == [1, 2]
    assert 0 < records(run)[-1]["val/quant_usage"] <= 1
