"""Inputs are sacred: --out never is, holds or sits inside an input; --force replaces only what arpctl
wrote; the final rename re-checks its target; a killed write is cleaned up; disk and path errors
are one line, exit 1, with nothing left behind."""

import contextlib
import json
import logging
import os
import subprocess
from pathlib import Path

import pytest

from arpctl.cli import main
from arpctl.data.lerobot import write_dataset
from arpctl.util.errors import ArpctlError
from arpctl.util.fsutil import try_lock
from cli_checks import leftovers, one_error_line
from fixtures import STOVE, write_bag, write_libero, write_recipe
from run_fixtures import QUICK, write_plain_dataset



def files_of(folder: Path) -> dict:
    return {p.relative_to(folder): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


# -- --out may never be, contain or sit inside an input ------------------------------------------

def test_train_never_writes_over_its_dataset(tmp_path, capsys):
    data = write_plain_dataset(tmp_path / "data" / "d")
    before = files_of(data)
    for out in (data, data / "runs" / "r", tmp_path / "data"):
        assert main(["train", str(data), "--out", str(out), *QUICK, "--force"]) == 2
        assert "input" in one_error_line(capsys)
    assert files_of(data) == before and not (data / "runs").exists()


def test_convert_never_writes_over_its_recordings(tmp_path, capsys):
    demo = write_libero(tmp_path / "rec" / STOVE, "turn on the stove", demos=1, steps=3)
    assert main(["convert", "libero", str(demo), "--out", str(tmp_path / "rec"), "--force"]) == 2
    assert "contains the input" in one_error_line(capsys)
    assert demo.is_file()
    bags = tmp_path / "bags"
    write_bag(bags / "b1", duration=0.3)
    recipe = write_recipe(tmp_path / "r.toml")
    before = files_of(bags)
    for out in (bags, bags / "ds"):
        assert main(["convert", "mcap", str(bags), "--recipe", str(recipe), "--out", str(out), "--force"]) == 2
        one_error_line(capsys)
    assert main(["convert", "mcap", str(bags), "--recipe", str(recipe), "--out", str(recipe), "--force"]) == 2
    one_error_line(capsys)
    assert files_of(bags) == before and recipe.is_file()


def test_ablate_never_deletes_its_datasets(tmp_path, capsys):
    data = write_plain_dataset(tmp_path / "abl" / "d")
    before = files_of(data)
    assert main(["ablate", "head", "--dataset", str(data), "--out", str(tmp_path / "abl"), "--force"]) == 2
    assert "contains the input" in one_error_line(capsys)
    assert files_of(data) == before


# -- --force replaces only what arpctl wrote ------------------------------------------------------

def test_force_keeps_folders_arpctl_did_not_write(tmp_path, capsys):
    data = write_plain_dataset(tmp_path / "d")
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "notes.txt").write_text("keep me")
    assert main(["train", str(data), "--out", str(mine), *QUICK, "--force"]) == 1
    assert "not an arpctl run" in one_error_line(capsys)
    assert main(["ablate", "head", "--dataset", str(data), "--out", str(mine), "--force", "--plan"]) == 1
    assert "not an arpctl ablation folder" in one_error_line(capsys)
    with pytest.raises(ArpctlError, match="not an arpctl dataset"):
        write_plain_dataset(mine, force=True)  # the writer itself refuses, whatever its caller checked
    assert (mine / "notes.txt").read_text() == "keep me" and sorted(p.name for p in mine.iterdir()) == ["notes.txt"]


# -- the final rename re-checks its target --------------------------------------------------------

def _slow_episodes(meanwhile):
    """Two episodes; between them another command writes the same --out (this one is still reading)."""
    import numpy as np

    from arpctl.data.episode import Episode

    rng = np.random.default_rng(0)
    for i in range(2):
        if i == 1:
            meanwhile()
        yield Episode(actions=rng.normal(size=(10, 2)).astype(np.float32),
                      states=rng.normal(size=(10, 1)).astype(np.float32), images={}, task="slow")


def episodes_in(dataset: Path) -> int:
    return json.loads((dataset / "meta" / "info.json").read_text())["total_episodes"]


def test_a_slow_write_never_replaces_what_appeared_meanwhile(tmp_path):
    out = tmp_path / "ds"
    with pytest.raises(ArpctlError, match="appeared while this command ran"):
        write_dataset(_slow_episodes(lambda: write_plain_dataset(out, episodes=3)), out, fps=10,
                      robot_type="x", provenance={})
    assert episodes_in(out) == 3 and leftovers(tmp_path) == []
    # --force was given for that dataset, but a third command replaced it meanwhile: kept as well
    with pytest.raises(ArpctlError, match="replaced by something else"):
        write_dataset(_slow_episodes(lambda: _replace(out, episodes=1)), out, fps=10, robot_type="x",
                      provenance={}, force=True)
    assert episodes_in(out) == 1 and leftovers(tmp_path) == []


def _replace(out: Path, episodes: int) -> None:
    import shutil

    other = write_plain_dataset(out.parent / "other", seed=2, episodes=episodes)
    shutil.rmtree(out)
    other.rename(out)


# -- a killed write is cleaned up by the next one ---------------------------------------------------

def test_leftovers_of_a_killed_write_are_removed_and_a_live_one_is_kept(tmp_path, caplog):
    out = tmp_path / "ds"
    dead = tmp_path / ".ds.tmp-dead1234"
    (dead / "new" / "meta").mkdir(parents=True)
    (dead / "new" / "meta" / "info.json").write_text("{}")  # half a dataset
    live = tmp_path / ".ds.tmp-live5678"
    live.mkdir()
    caplog.set_level(logging.INFO, logger="arpctl")  # not left to whichever test ran main() before
    fd = try_lock(live, directory=True)  # another process, still writing
    try:
        write_plain_dataset(out)
        assert leftovers(tmp_path) == [live.name]
        assert "removed .ds.tmp-dead1234" in caplog.text
    finally:
        os.close(fd)


def test_a_kill_mid_swap_puts_the_old_output_back(tmp_path):
    out = write_plain_dataset(tmp_path / "ds")
    before = files_of(out)
    parked = tmp_path / ".ds.tmp-swap0000"
    (parked / "new").mkdir(parents=True)
    out.rename(parked / "old")  # killed between moving the old one aside and renaming the new one in
    with pytest.raises(ArpctlError, match="already exists"):
        write_plain_dataset(out, seed=1)  # the old dataset is back, so it is not free
    assert files_of(out) == before and leftovers(tmp_path) == []


# -- disk and path errors: one line, exit 1, nothing left -----------------------------------------

def test_out_under_a_file_or_as_a_file(tmp_path, capsys):
    data = write_plain_dataset(tmp_path / "d")
    demo = write_libero(tmp_path / "rec" / STOVE, "turn on the stove", demos=1, steps=3)
    a_file = tmp_path / "notes.txt"
    a_file.write_text("x")
    assert main(["convert", "libero", str(demo), "--out", str(a_file / "ds")]) == 1
    assert "is a file, not a folder" in one_error_line(capsys)
    assert main(["train", str(data), "--out", str(a_file), *QUICK]) == 1
    assert "exists and is not a folder" in one_error_line(capsys)
    assert main(["train", str(data), "--out", str(a_file / "run"), *QUICK]) == 1
    assert "is a file, not a folder" in one_error_line(capsys)
    assert a_file.read_text() == "x"


@contextlib.contextmanager
def small_filesystem(path: Path, size: str, read_only: bool = False):
    """A real tmpfs of `size` (root only: `mount -t tmpfs` is the one way to fill a disk for real)."""
    if os.geteuid() != 0:
        pytest.skip("mounting a tmpfs needs root")
    path.mkdir()
    options = f"size={size}" + (",ro" if read_only else "")
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", options, "tmpfs", str(path)], capture_output=True)
    if done.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {done.stderr.decode().strip()}")
    try:
        yield path
    finally:
        subprocess.run(["umount", str(path)], check=True)


def test_read_only_folder(tmp_path, capsys):
    data = write_plain_dataset(tmp_path / "d")
    demo = write_libero(tmp_path / "rec" / STOVE, "turn on the stove", demos=1, steps=3)
    with small_filesystem(tmp_path / "ro", "1m", read_only=True) as ro:
        assert main(["convert", "libero", str(demo), "--out", str(ro / "ds")]) == 1
        assert "not writable" in one_error_line(capsys)
        assert main(["train", str(data), "--out", str(ro / "run"), *QUICK]) == 1
        assert "not writable" in one_error_line(capsys)


def test_disk_full(tmp_path, capsys):
    import h5py
    import numpy as np

    demo = write_libero(tmp_path / "rec" / STOVE, "turn on the stove", demos=2, steps=40, size=128)
    with h5py.File(demo, "r+") as f:  # noise does not compress: the video outgrows the disk
        for d in ("demo_0", "demo_1"):
            for camera in ("agentview_rgb", "eye_in_hand_rgb"):
                images = f[f"data/{d}/obs/{camera}"]
                images[...] = np.random.default_rng(0).integers(0, 256, images.shape, dtype=np.uint8)
    with small_filesystem(tmp_path / "full", "1m") as disk:  # the dataset takes 1.6 MB
        assert main(["convert", "libero", str(demo), "--out", str(disk / "ds")]) == 1
        assert "No space left on device" in one_error_line(capsys, skip=("convert: ",))
        assert list(disk.iterdir()) == []  # neither a dataset nor a hidden temp folder
    data = write_plain_dataset(tmp_path / "d")
    with small_filesystem(tmp_path / "tiny", "100k") as disk:  # config.json fits, the checkpoint does not
        assert main(["train", str(data), "--out", str(disk / "run"), *QUICK]) == 1
        assert "No space left on device" in one_error_line(capsys, skip=("convert: ",))
        assert list(disk.iterdir()) == []  # a run that never reached a checkpoint leaves no folder


def test_locking_a_vanished_folder_creates_nothing(tmp_path):
    """A leftover cleaned by another process between listing and locking is skipped, not made a file."""
    gone = tmp_path / ".ds.tmp-gone"
    assert try_lock(gone, directory=True) is None
    assert not os.path.lexists(gone)
