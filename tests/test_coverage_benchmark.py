"""benchmarks/coverage.py: success against the distance from each evaluation layout to the nearest demo's."""

import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import coverage  # noqa: E402

from mw_fixtures import TASK  # noqa: E402


def test_nearest_distance_and_thirds():
    points = np.array([[0.0, 0, 0], [0.1, 0, 0], [0.3, 0, 0]])
    refs = np.array([[0.0, 0, 0], [0.2, 0, 0]])
    assert np.allclose(coverage.nearest_distance(points, refs), [0.0, 0.1, 0.1])
    distance = np.array([0.05, 0.01, 0.03, 0.02, 0.06, 0.04])
    success = np.array([0.0, 1.0, 0.5, 1.0, 0.0, 0.5])
    parts = coverage.relation(distance, success)
    assert parts["correlation"] < -0.9
    assert [t["success"] for t in parts["thirds"]] == [100.0, 50.0, 0.0]
    assert parts["thirds"][0] == {"from_cm": 1.0, "to_cm": 2.0, "episodes": 2, "success": 100.0}
    assert coverage.relation(distance, np.ones(6))["correlation"] is None  # no spread: no correlation


def test_a_run_evaluated_on_its_demos_layouts_succeeds_nearest(tmp_path, capsys):
    from arpctl.evaluate.rollout import episode_seed
    from arpctl.sources.metaworld import collect_metaworld

    # demos on the seeds of evaluation episodes 0-2 of training seed 0: those episodes are 0 cm away
    demos = tmp_path / "demos"
    collect_metaworld([TASK], 3, demos, seed=episode_seed(0, 0), image_size=32, progress=False)
    kept = json.loads((demos / "meta" / "arpctl_provenance.json").read_text())["seeds"][TASK]
    assert kept == [episode_seed(0, i) for i in range(3)]
    run = tmp_path / "run"
    run.mkdir()
    outcomes = [[1, 1, 1, 0, 0, 0], [1, 1, 0, 0, 0, 0]]
    (run / "eval.jsonl").write_text("".join(json.dumps({"task": TASK, "episodes": 6, "successes": o}) + "\n"
                                            for o in outcomes))

    (run / "config.json").write_text(json.dumps({"dataset": str(demos)}))
    assert coverage.main([str(run)]) == 1  # no training seed: not a run's config
    assert "config.train.seed" in capsys.readouterr().err
    (run / "config.json").write_text(json.dumps({"dataset": str(tmp_path / "moved"), "config": {"train": {"seed": 0}}}))
    assert coverage.main([str(run)]) == 1  # the run's dataset has moved
    assert "arpctl_provenance.json: missing" in capsys.readouterr().err
    assert coverage.main([str(run), "--dataset", str(demos)]) == 0
    report = json.loads(capsys.readouterr().out)
    (entry,) = report["runs"]
    assert entry["evaluations"] == 2 and entry["episodes"] == 6 and entry["demos"] == 3
    assert entry["mean_success"] == 41.7
    box = entry["parts"]["object"]  # the button's box moves at every reset
    assert box["thirds"][0]["to_cm"] == 0.0 and box["thirds"][0]["success"] == 100.0
    assert box["thirds"][-1]["from_cm"] > 0 and box["thirds"][-1]["success"] == 0.0
    assert box["correlation"] < 0
    assert report["pooled"][TASK]["episodes"] == 6
