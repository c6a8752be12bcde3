"""Scripted Meta-World demos -> dataset: the collector, the CLI, and reading it back."""

import json

import numpy as np
import pyarrow.parquet as pq
import pytest

from arpctl.cli import main
from arpctl.data.reader import ChunkDataset
from arpctl.envs.metaworld import MetaWorldEnv
from arpctl.util.errors import ArpctlError, UsageError
from arpctl.sources.metaworld import EXTRA_STEPS, collect_metaworld, expert_policy, record_demo


def test_demo_stops_a_few_steps_after_success():
    with MetaWorldEnv("reach-v3", image_size=16) as env:
        episode, ok = record_demo(env, expert_policy("reach-v3"), 0, 0.0, np.random.default_rng(0))
        assert ok and episode.success and episode.task == "reach-v3"
        assert episode.images["corner2"].shape == (episode.length, 16, 16, 3)
        assert np.abs(episode.actions).max() <= 1.0
        # Replaying the recorded actions from the same seed reproduces the states and the success.
        env.reset(seed=0)
        successes = [env.step(a)[3]["success"] for a in episode.actions]
        assert successes[-EXTRA_STEPS - 1] and not successes[-EXTRA_STEPS - 2]


def test_noisy_demos_execute_perturbed_actions_and_record_the_experts():
    expert = expert_policy("reach-v3")
    with MetaWorldEnv("reach-v3", image_size=16) as env:
        clean, _ = record_demo(env, expert, 0, 0.0, np.random.default_rng(0))
        noisy, ok = record_demo(env, expert, 0, 0.1, np.random.default_rng(0))
        assert ok
        # the same start gives the same expert action; the perturbed execution then drifts
        assert np.array_equal(clean.actions[0], noisy.actions[0])
        assert np.abs(noisy.states[1:6] - clean.states[1:6]).max() > 1e-4
        # what was recorded is not what was executed: replaying it does not retrace the noisy states
        env.reset(seed=0)
        replayed = [env.step(a)[0]["state"] for a in noisy.actions[:5]]
        assert np.abs(np.stack(replayed) - noisy.states[1:6]).max() > 1e-4


def test_failed_demos_are_dropped_and_counted(tmp_path):
    # With 48 steps the reach expert makes it on seeds 0 and 2 but not on seed 1.
    summary = collect_metaworld("reach-v3", 2, tmp_path / "ds", image_size=16, max_steps=48,
                                progress=False)
    assert summary["episodes"] == 2 and summary["failed"] == {"reach-v3": 1}
    prov = json.loads((tmp_path / "ds/meta/arpctl_provenance.json").read_text())
    assert prov["seeds"] == {"reach-v3": [0, 2]} and prov["failed_seeds"] == {"reach-v3": [1]}
    assert prov["experts"] == {"reach-v3": "SawyerReachV3Policy"}


def test_expert_that_never_succeeds_writes_nothing(tmp_path):
    with pytest.raises(ArpctlError, match=r"reach-v3: the scripted expert succeeded on only 0 of 12"):
        collect_metaworld("reach-v3", 1, tmp_path / "ds", image_size=16, max_steps=5, progress=False)
    assert list(tmp_path.iterdir()) == []


def test_multi_task_dataset(tmp_path):
    summary = collect_metaworld(["reach-v3", "button-press-topdown-v3"], 1, tmp_path / "ds",
                                seed=4, image_size=32, progress=False)
    assert summary["tasks"] == ["reach-v3", "button-press-topdown-v3"]
    ds = ChunkDataset(tmp_path / "ds", horizon=8)
    assert ds.tasks == ["reach-v3", "button-press-topdown-v3"] and ds.num_episodes == 2
    assert ds.fps == 80.0 and ds.action_dim == 4 and ds.state_dim == 8
    b = ds.batch(ds.sample_ids([1])[:1])
    assert b["task_index"].tolist() == [1]


def test_cli_collect_and_read_back(tmp_path, capsys):
    out = tmp_path / "mw"
    args = ["collect", "metaworld", "--task", "button-press-topdown-v3", "--episodes", "2",
            "--out", str(out), "--image-size", "64", "--seed", "3", "--json", "--no-progress"]
    assert main(args) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["episodes"] == 2 and summary["cameras"] == ["corner2"]
    assert main(args) == 1  # exists, no --force
    assert "already exists" in capsys.readouterr().err

    # Train on what the policy will see: the frames the reader gives back are the frames the
    # environment renders at evaluation, pixel for pixel (lossless storage).
    with MetaWorldEnv("button-press-topdown-v3", image_size=64) as env:
        original, _ = record_demo(env, expert_policy("button-press-topdown-v3"), 3, 0.0,
                                  np.random.default_rng(0))
    ds = ChunkDataset(out, horizon=16)
    ids = ds.sample_ids([0])
    assert len(ids) == original.length
    b = ds.batch(ids)
    np.testing.assert_allclose(b["states"][:, 0], original.states, atol=1e-6)
    np.testing.assert_allclose(b["actions"][:, 0], original.actions, atol=1e-6)
    decoded = b["images"]["corner2"][:, 0].astype(np.int16)
    frames = original.images["corner2"].astype(np.int16)
    gap = np.abs(decoded - frames)
    assert gap.max() == 0, f"train/eval pixel gap: max {gap.max()}, mean {gap.mean():.3f} grey levels"
    episodes = pq.read_table(out / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    assert episodes[1]["dataset_from_index"] == original.length


def test_cli_usage_errors(tmp_path, capsys):
    base = ["collect", "metaworld", "--episodes", "1", "--out", str(tmp_path / "x"), "--no-progress"]
    assert main(base + ["--task", "pick-place-v9"]) == 2
    assert "pick-place-v3" in capsys.readouterr().err
    assert main(base + ["--task", "reach-v3", "--image-size", "63"]) == 2
    assert main(base + ["--task", "reach-v3,push-v9"]) == 2
    assert "push-v9" in capsys.readouterr().err
    with pytest.raises(UsageError):
        collect_metaworld([], 1, tmp_path / "y")
    assert not (tmp_path / "x").exists()


def test_two_cameras_are_two_videos_read_back_as_rendered(tmp_path, capsys):
    out = tmp_path / "views"
    assert main(["collect", "metaworld", "--task", "reach-v3", "--episodes", "1", "--out", str(out),
                 "--image-size", "32", "--camera", "corner2", "--camera", "corner3,corner2", "--json",
                 "--no-progress"]) == 0
    assert json.loads(capsys.readouterr().out)["cameras"] == ["corner2", "corner3"]
    info = json.loads((out / "meta/info.json").read_text())
    assert {"observation.images.corner2", "observation.images.corner3"} <= set(info["features"])
    with MetaWorldEnv("reach-v3", image_size=32, camera=["corner2", "corner3"]) as env:
        original, _ = record_demo(env, expert_policy("reach-v3"), 0, 0.0, np.random.default_rng(0))
    b = ChunkDataset(out, horizon=4).batch(np.arange(original.length))
    for camera in ("corner2", "corner3"):
        assert np.array_equal(b["images"][camera][:, 0], original.images[camera])
    # the views differ: not one camera written twice
    assert not np.array_equal(original.images["corner2"], original.images["corner3"])


def test_an_unknown_camera_names_the_valid_ones_and_writes_nothing(tmp_path, capsys):
    out = tmp_path / "x"
    assert main(["collect", "metaworld", "--task", "reach-v3", "--episodes", "1", "--out", str(out),
                 "--image-size", "32", "--camera", "corner2,wrist", "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "'wrist'" in err and "corner3" in err and len(err.strip().splitlines()) == 1
    assert not out.exists()
