"""gstvla-compare: demo runs side by side, sorted by the chosen axis, with the numbers of their results."""

import json

import pytest

from lerobot_gstvla.experiments.compare import CompareConfig, compare


def _results(root, episodes, steps, reach, overall, ci, heldout=None):
    run = root / f"demo_{episodes}"
    run.mkdir()
    results = {
        "config": {"episodes": episodes, "steps": steps, "n_action_steps": 5},
        "eval": {
            "GST-VLA": {
                "reach": {"pc_success": reach, "n_episodes": 20, "ci95": [10.0, 50.0]},
                "overall": {"pc_success": overall, "n_episodes": 20, "ci95": ci},
            }
        },
        "dacot_and_latency": {"parse_rate": 0.875, "c1_cm": 4.25},
        "total_seconds": 1500.0,
    }
    if heldout is not None:
        results["loss_terms"] = {"train": {"flow_loss": 0.1}, "heldout": {"flow_loss": heldout}}
    (run / "results.json").write_text(json.dumps(results))
    return run


def test_compare_sorts_runs_by_the_axis_and_reports_their_numbers(tmp_path):
    big = _results(tmp_path, 192, [600, 1200, 600], 45.0, 27.5, [20.0, 36.0], heldout=0.6)
    small = _results(tmp_path, 48, [600, 1200, 600], 40.0, 20.0, [13.0, 30.0])  # predates loss_terms
    cfg = CompareConfig(runs=[str(big), str(small)], out=str(tmp_path / "cmp"), measure_missing=False)
    table = compare(cfg).splitlines()
    assert table[0].startswith("| run | episodes | steps | actions per inference | reach | overall [95 %]")
    assert table[2] == "| demo_48 | 48 | 2400 | 5 | 40 % | 20.0 % [13-30] | 88 % | 4.2 | - | - | 25.0 |"
    assert (
        table[3]
        == "| demo_192 | 192 | 2400 | 5 | 45 % | 27.5 % [20-36] | 88 % | 4.2 | 0.100 | 0.600 | 25.0 |"
    )
    assert (tmp_path / "cmp" / "compare.png").stat().st_size > 10_000
    assert (tmp_path / "cmp" / "compare.md").read_text().splitlines() == table


def test_compare_names_a_run_without_results_and_a_wrong_axis(tmp_path):
    with pytest.raises(FileNotFoundError, match="results.json: not a finished gstvla-demo run"):
        compare(CompareConfig(runs=[str(tmp_path)], out=str(tmp_path / "cmp")))
    with pytest.raises(ValueError, match="--x=frames: choose one of"):
        compare(CompareConfig(runs=[str(tmp_path)], x="frames"))
