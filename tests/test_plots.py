import json
import logging

import numpy as np
import pytest

from arpctl.ablate.figures import pairing_ratio, plot_alignment_tsne
from arpctl.train.curves import SUCCESS_PANEL, plot_training_curves, run_curves
from arpctl.util.errors import ArpctlError, UsageError

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _write_run(run_dir, offset=0.0, epochs=4, eval_rows=True):
    run_dir.mkdir(parents=True)
    lines = []
    for e in range(epochs):
        lines.append({"stage": "tokenizer", "epoch": e, "step": 10 * e, "time_s": 1.5 * e,
                      "train/recon_l1": 1 / (e + 1) + offset, "val/recon_l1": 1.1 / (e + 1),
                      "train/align_loss": 2.0 - 0.1 * e, "train/retrieval_top1": 0.1 * e})
    for e in range(epochs):
        lines.append({"stage": "policy", "epoch": e, "step": 10 * e, "train/prior_ce": 3 - 0.2 * e,
                      "val/token_acc": 0.2 * e, "lambda": e / epochs, "note": "text is not a curve"})
    text = "\n".join(json.dumps(rec) for rec in lines)
    (run_dir / "metrics.jsonl").write_text(text + '\n{"stage": "policy", "epo\n[1, 2]\n{"stage": "policy"}\n')
    if eval_rows:
        (run_dir / "eval.jsonl").write_text("".join(
            json.dumps({"epoch": e, "success_rate": 0.25 * e + offset, "episodes": 20}) + "\n"
            for e in range(0, epochs, 2)))
    return run_dir


def _assert_png(path):
    from matplotlib.image import imread

    data = path.read_bytes()
    assert data[:8] == PNG_MAGIC and len(data) > 5000
    height, width = imread(path).shape[:2]
    assert height > 100 and width > 100


def test_curves_of_two_runs_with_malformed_lines(tmp_path, caplog):
    runs = {"ARP": _write_run(tmp_path / "a"), "no align": _write_run(tmp_path / "b", offset=0.2)}
    out = tmp_path / "curves.png"
    with caplog.at_level(logging.WARNING, logger="arpctl"):
        titles = plot_training_curves(runs, out)
    _assert_png(out)
    assert titles[:4] == ["tokenizer: train/align_loss", "tokenizer: train/recon_l1",
                          "tokenizer: val/recon_l1", "tokenizer: train/retrieval_top1"]
    assert set(titles[4:-1]) == {"policy: train/prior_ce", "policy: val/token_acc", "policy: lambda"}
    assert titles[-1] == SUCCESS_PANEL
    # Three malformed lines per run (cut JSON, not an object, no epoch), each named by file:line.
    assert sum("metrics.jsonl:9: skipped" in r.message for r in caplog.records) == 2
    assert sum("skipped" in r.message for r in caplog.records) == 6


def test_one_run_folder_and_key_filter(tmp_path):
    run = _write_run(tmp_path / "run", eval_rows=False)
    out = run / "curves.png"
    assert plot_training_curves(run, out, keys=["train/recon_l1", "lambda"]) == [
        "tokenizer: train/recon_l1", "policy: lambda"]
    _assert_png(out)


def test_records_of_one_epoch_are_averaged(tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    (run / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in [
        {"stage": "policy", "epoch": 0, "step": 1, "train/prior_ce": 2.0},
        {"stage": "policy", "epoch": 0, "step": 2, "train/prior_ce": 4.0},
        {"stage": "policy", "epoch": 1, "step": 3, "train/prior_ce": 1.0, "flag": True}]))
    curves = run_curves(run)
    assert dict(curves[("policy", "train/prior_ce")]) == {0: [2.0, 4.0], 1: [1.0]}
    assert ("policy", "flag") not in curves and ("policy", "step") not in curves


def test_runs_without_metrics_are_skipped_then_an_error(tmp_path, caplog):
    good = _write_run(tmp_path / "good")
    empty = tmp_path / "empty"
    empty.mkdir()
    with caplog.at_level(logging.WARNING, logger="arpctl"):
        plot_training_curves({"good": good, "empty": empty}, tmp_path / "c.png")
    assert any("run 'empty' skipped" in r.message for r in caplog.records)
    with pytest.raises(ArpctlError, match="no training metrics to plot"):
        plot_training_curves({"empty": empty}, tmp_path / "d.png")
    assert not (tmp_path / "d.png").exists()


def test_redraw_replaces_the_png_and_a_failure_keeps_the_old_one(tmp_path):
    run = _write_run(tmp_path / "run")
    out = tmp_path / "curves.png"
    out.write_bytes(b"old")
    with pytest.raises(ArpctlError):
        plot_training_curves({"missing": tmp_path / "nothing"}, out)
    assert out.read_bytes() == b"old"
    plot_training_curves(run, out)
    _assert_png(out)
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []


def test_pairing_ratio_by_hand():
    eye = np.eye(3)
    assert pairing_ratio(eye, eye) == 0.0
    # Pairs 0, 1 coincide, pair 2 is opposite: paired mean 2/3; every unpaired distance sqrt(2).
    flipped = eye * [[1.0], [1.0], [-1.0]]
    assert pairing_ratio(eye, flipped) == pytest.approx((2 / 3) / np.sqrt(2))
    # Unpaired points all coincide: no scale to compare against.
    assert np.isnan(pairing_ratio(eye[:2], eye[1::-1]))


def test_tsne_ratio_lower_when_aligned(tmp_path):
    rng = np.random.default_rng(0)
    visual = rng.normal(size=(48, 12))
    aligned = 3.0 * visual + 0.2 * rng.normal(size=visual.shape)   # scale does not matter: normalised
    unrelated = rng.normal(size=visual.shape)
    out = tmp_path / "tsne.png"
    ratios = plot_alignment_tsne({"without alignment": (visual, unrelated),
                                  "with alignment": (visual, aligned)}, out, seed=0)
    _assert_png(out)
    assert list(ratios) == ["without alignment", "with alignment"]
    assert ratios["with alignment"] < 0.3 < 0.8 < ratios["without alignment"] < 1.2


def test_tsne_bad_shapes(tmp_path):
    with pytest.raises(UsageError, match="one shape"):
        plot_alignment_tsne({"x": (np.zeros((10, 4)), np.zeros((10, 3)))}, tmp_path / "t.png")
    with pytest.raises(UsageError, match="at least 4 pairs"):
        plot_alignment_tsne({"x": (np.ones((3, 4)), np.ones((3, 4)))}, tmp_path / "t.png")
    assert not (tmp_path / "t.png").exists()


def test_importing_stays_light():
    import subprocess
    import sys

    code = ("import sys, arpctl.train.curves, arpctl.ablate.figures, arpctl.ablate.tables, arpctl.ablate.specs; "
            "print(sorted(m for m in ('matplotlib', 'sklearn', 'torch') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"
