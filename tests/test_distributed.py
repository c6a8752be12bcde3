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
         "--set", "vision.state_dropout=0", "--head", "mlp", "--tokenizer-epochs", "3", "--policy-epochs", "2",
         "--steps-per-epoch", "2",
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


def _update_a_vq_then_broadcast(rank: int, init_file: str, out: str) -> None:
    """One of two gloo ranks: the same VQ, an EMA step on this rank's own latents, then broadcast_buffers."""
    import torch
    import torch.distributed as dist

    from arpctl.quantizers.vq import VQ
    from arpctl.train.distributed import broadcast_buffers

    dist.init_process_group("gloo", init_method=f"file://{init_file}", rank=rank, world_size=2)
    try:
        torch.manual_seed(0)
        vq = VQ(codebook_size=8, dim=3).train()
        torch.manual_seed(100 + rank)  # each rank its own slice of the batch
        vq(torch.randn(2, 16, 3, requires_grad=True))
        before = {k: v.clone() for k, v in vq.state_dict().items()}
        broadcast_buffers(vq)
        torch.save({"before": before, "after": vq.state_dict()}, f"{out}/rank{rank}.pt")
    finally:
        dist.destroy_process_group()


def test_broadcast_buffers_makes_every_rank_hold_rank_0s_codebook(tmp_path):
    import torch
    import torch.multiprocessing as mp

    mp.spawn(_update_a_vq_then_broadcast, args=(str(tmp_path / "init"), str(tmp_path)), nprocs=2)
    zero, one = (torch.load(tmp_path / f"rank{r}.pt") for r in (0, 1))
    assert not torch.equal(zero["before"]["codebook"], one["before"]["codebook"])  # the EMA step differed
    for key, value in zero["before"].items():
        assert torch.equal(one["after"][key], value), key  # rank 1 now holds rank 0's, every dtype included
        assert torch.equal(zero["after"][key], value), key


def test_a_vq_tokenizer_trains_data_parallel(demos, tmp_path, workers_import_this_checkout):
    run = tmp_path / "vq"
    assert main(["train", str(demos), "--out", str(run), *TINY, "--quantizer", "vq", "--stage", "tokenizer",
                 "--tokenizer-epochs", "2", "--steps-per-epoch", "2", "--device", "cpu", "--nproc", "2"]) == 0
    assert [r["epoch"] for r in records(run)] == [1, 2]
    assert 0 < records(run)[-1]["val/quant_usage"] <= 1
