"""A run belongs to one dataset and one writer: --resume and reuse check the dataset's fingerprint,
a lock keeps a second writer out, a failed start leaves nothing, a kill leaves nothing duplicated,
and bad run files are one line naming the file and field."""

import json
import os
import shutil
from pathlib import Path

import pytest

from arpctl.cli import main
from arpctl.data.fingerprint import dataset_fingerprint, dataset_fingerprints
from arpctl.train.run_guard import LOCK
from arpctl.util.fsutil import try_lock
from cli_checks import one_error_line
from run_fixtures import QUICK, write_plain_dataset


def train(data, run, *extra) -> int:
    return main(["train", str(data), "--out", str(run), *QUICK, *extra])


def epochs(run: Path, stage: str) -> list[int]:
    records = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    return [r["epoch"] for r in records if r["stage"] == stage]


def unfinish(run: Path, stage: str) -> None:
    """As if the run had been interrupted after this stage's first epoch."""
    path = run / stage / "state.json"
    state = json.loads(path.read_text())
    state["done"] = False
    path.write_text(json.dumps(state))


@pytest.fixture(scope="module")
def two_datasets(tmp_path_factory):
    root = tmp_path_factory.mktemp("data")
    return write_plain_dataset(root / "a", seed=0), write_plain_dataset(root / "b", seed=1)


@pytest.fixture(scope="module")
def tokenizer_run(two_datasets, tmp_path_factory):
    run = tmp_path_factory.mktemp("runs") / "tok"
    assert train(two_datasets[0], run, "--stage", "tokenizer") == 0
    return run


def test_a_run_refuses_another_dataset_of_the_same_shape(two_datasets, tokenizer_run, tmp_path, capsys):
    a, b = two_datasets
    run = tmp_path / "run"
    shutil.copytree(tokenizer_run, run)
    unfinish(run, "tokenizer")
    config = (run / "config.json").read_bytes()
    assert train(b, run, "--stage", "tokenizer", "--resume") == 1
    assert "not the dataset" in one_error_line(capsys)
    finished = tmp_path / "finished"
    shutil.copytree(tokenizer_run, finished)
    assert train(b, finished, "--stage", "policy") == 1  # Stage II on top of its tokenizer
    assert "not the dataset" in one_error_line(capsys) and not (finished / "policy").exists()
    assert train(b, tmp_path / "other", "--stage", "policy", "--tokenizer-from", str(tokenizer_run)) == 1
    assert "not the dataset" in one_error_line(capsys)
    assert (run / "config.json").read_bytes() == config and not (tmp_path / "other").exists()
    # the same data under another path is the same dataset
    moved = tmp_path / "a-copy"
    shutil.copytree(a, moved)
    assert train(moved, run, "--stage", "tokenizer", "--resume") == 0


def written_again(dataset: Path, out: Path, **changes) -> Path:
    """A copy whose provenance differs as a second write of the same demos does (its `created`
    time; measured: every other file of two collections with one seed is byte-identical), plus `changes`."""
    shutil.copytree(dataset, out)
    provenance = out / "meta" / "arpctl_provenance.json"
    doc = json.loads(provenance.read_text())
    assert "created" in doc
    provenance.write_text(json.dumps({**doc, "created": "2031-01-01T00:00:00Z", **changes}))
    return out


def test_the_same_data_written_again_is_the_same_dataset_and_older_runs_still_match(two_datasets, tokenizer_run,
                                                                                   tmp_path, capsys):
    a = two_datasets[0]
    again = written_again(a, tmp_path / "a-again")
    assert dataset_fingerprint(again) == dataset_fingerprint(a)
    assert dataset_fingerprints(again)[1] != dataset_fingerprints(a)[1]  # the old fingerprint hashed the time
    assert train(again, tmp_path / "reuse", "--stage", "policy", "--tokenizer-from", str(tokenizer_run)) == 0
    other = written_again(a, tmp_path / "a-other-source", sources=["somewhere else"])
    assert train(other, tmp_path / "refused", "--stage", "policy", "--tokenizer-from", str(tokenizer_run)) == 1
    assert "not the dataset" in one_error_line(capsys) and not (tmp_path / "refused").exists()
    # a run written before stored the fingerprint with the time: it resumes on its own data only
    old = tmp_path / "old"
    shutil.copytree(tokenizer_run, old)
    unfinish(old, "tokenizer")
    doc = json.loads((old / "config.json").read_text())
    (old / "config.json").write_text(json.dumps({**doc, "dataset_fingerprint": dataset_fingerprints(a)[1]}))
    assert train(again, old, "--stage", "tokenizer", "--resume") == 1
    assert "not the dataset" in one_error_line(capsys)
    assert train(a, old, "--stage", "tokenizer", "--resume") == 0


def test_one_writer_at_a_time(two_datasets, tokenizer_run, tmp_path, capsys):
    run = tmp_path / "run"
    shutil.copytree(tokenizer_run, run)
    unfinish(run, "tokenizer")
    before = {p: p.read_bytes() for p in sorted(run.rglob("*")) if p.is_file()}
    fd = try_lock(run / LOCK)  # another `arpctl train` holds it: an flock from another open file
    try:
        assert train(two_datasets[0], run, "--stage", "tokenizer", "--resume") == 1
        assert "another arpctl process is training this run" in one_error_line(capsys)
    finally:
        os.close(fd)
    assert {p: p.read_bytes() for p in sorted(run.rglob("*")) if p.is_file()} == before


def test_resume_and_force_conflict(two_datasets, tokenizer_run, capsys):
    before = (tokenizer_run / "tokenizer" / "model.safetensors").read_bytes()
    assert train(two_datasets[0], tokenizer_run, "--resume", "--force") == 2
    assert "conflict" in one_error_line(capsys)
    assert (tokenizer_run / "tokenizer" / "model.safetensors").read_bytes() == before


def test_a_failed_start_leaves_no_run_folder(two_datasets, tmp_path, capsys, monkeypatch):
    run = tmp_path / "run"
    assert train(two_datasets[0], run, "--lr", "-1") == 2
    assert "--lr" in one_error_line(capsys) and not run.exists()
    # interrupted in its first epoch, before any checkpoint: nothing to resume, so nothing is kept
    import arpctl.train.loop as loop

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(loop, "save_stage", interrupted)
    assert train(two_datasets[0], run) == 130
    assert not run.exists()
    monkeypatch.undo()
    assert train(two_datasets[0], run) == 0  # the corrected retry needs no --force


def test_a_kill_during_the_first_checkpoint_write_duplicates_nothing(two_datasets, tokenizer_run, tmp_path):
    run = tmp_path / "run"
    shutil.copytree(tokenizer_run, run)
    # the kill came after epoch 1's metrics line, while its checkpoint was being written
    (run / "tokenizer").rename(run / ".tokenizer.tmp-killed")
    (run / ".metrics.jsonl.abc123").write_text("half")
    assert train(two_datasets[0], run, "--stage", "tokenizer", "--resume") == 0
    assert epochs(run, "tokenizer") == [1]
    assert sorted(p.name for p in run.iterdir() if p.name.startswith(".")) == [LOCK]


def test_a_kill_mid_checkpoint_swap_resumes_from_the_old_checkpoint(two_datasets, tokenizer_run, tmp_path):
    run = tmp_path / "run"
    shutil.copytree(tokenizer_run, run)
    parked = run / ".tokenizer.tmp-swap"
    (parked / "new").mkdir(parents=True)
    (run / "tokenizer").rename(parked / "old")
    weights = (parked / "old" / "model.safetensors").read_bytes()
    assert train(two_datasets[0], run, "--stage", "policy") == 0  # on top of the restored tokenizer
    assert (run / "tokenizer" / "model.safetensors").read_bytes() == weights and not parked.exists()


def _edit_config(run: Path, edit) -> None:
    doc = json.loads((run / "config.json").read_text())
    edit(doc)
    (run / "config.json").write_text(json.dumps(doc))


@pytest.mark.parametrize("edit, needle", [
    (lambda d: d["config"]["tokenizer"].update(width="32"), "config.tokenizer.width: expected an integer"),
    (lambda d: d["config"]["tokenizer"].update(width=-32), "config.tokenizer.width: expected >= 1"),
    (lambda d: d["dataset_meta"].update(action_dim=7), "dataset_meta.action_low: expected 7"),
    (lambda d: d["config"]["train"].update(sed=0), "config.train.sed: unknown key"),
])
def test_bad_config_json_is_one_line(tokenizer_run, tmp_path, capsys, edit, needle):
    run = tmp_path / "run"
    shutil.copytree(tokenizer_run, run)
    _edit_config(run, edit)
    assert main(["info", str(run)]) == 1
    line = one_error_line(capsys)
    assert str(run / "config.json") in line and needle in line


@pytest.mark.parametrize("damage, needle", [
    ("optimizer", "optimizer.safetensors: not a readable safetensors file"),
    ("rng", "rng.safetensors: not a readable safetensors file"),
    ("step", "state.json: field 'step' missing"),
])
def test_bad_checkpoint_files_on_resume(two_datasets, tokenizer_run, tmp_path, capsys, damage, needle):
    run = tmp_path / "run"
    shutil.copytree(tokenizer_run, run)
    unfinish(run, "tokenizer")
    folder = run / "tokenizer"
    if damage == "step":
        state = json.loads((folder / "state.json").read_text())
        del state["step"]
        (folder / "state.json").write_text(json.dumps(state))
    else:
        path = folder / f"{damage}.safetensors"
        data = bytearray(path.read_bytes())
        data[10:40] = bytes(30)
        path.write_bytes(bytes(data))
    assert train(two_datasets[0], run, "--stage", "tokenizer", "--resume") == 1
    assert needle in one_error_line(capsys)
