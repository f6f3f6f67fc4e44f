"""The training-step benchmark section (bench/train.py) in its quick mode: the rows and their parts. Nothing
here asserts a time; the sums are checked within a tolerance wide enough for a machine shared with other
jobs."""

from __future__ import annotations

import pytest

from lerobot_gstvla.bench import cli, train

PARTS = ("data", "preprocess", "forward", "backward", "optimizer", "update", "step")


@pytest.fixture(scope="module")
def rows():
    return train.run(quick=True)


def by_part(rows, preset, stage, path):
    return {r["part"]: r for r in rows if (r["preset"], r["stage"], r["path"]) == (preset, stage, path)}


def test_train_is_a_section_of_the_benchmark_driver():
    assert cli.SECTIONS["train"] == "lerobot_gstvla.bench.train"


def test_every_timed_run_has_every_part_with_a_median_and_a_minimum(rows):
    assert all(r["section"] == "train" and r["ms"] >= 0 for r in rows)
    for stage, path in train.QUICK_TINY:
        parts = by_part(rows, "tiny", stage, path)
        assert set(PARTS) | {f"forward.{m}" for m in train.MODULES} | {"encoder_miss"} <= set(parts)
        assert all(0 < parts[p]["min_ms"] <= parts[p]["ms"] for p in PARTS)
        assert parts["data"]["first_update_s"] > 0 and parts["update"]["batch"] == train.BATCH
    stages = {r["stage"] for r in rows if r["preset"] == "paper"}
    assert stages and {"forward", "backward", "optimizer", "update"} <= set(
        by_part(rows, "paper", min(stages), "plain")
    )


def test_the_parts_add_up_to_the_totals(rows):
    """forward + backward + optimizer is the update, data + preprocess + update the step, and the plain
    forward's modules (profiled) are its forward, each within a wide tolerance."""
    for stage, path in train.QUICK_TINY:
        p = {k: r["ms"] for k, r in by_part(rows, "tiny", stage, path).items()}
        update = p["forward"] + p["backward"] + p["optimizer"]
        assert 0.6 * p["update"] < update < 1.6 * p["update"]
        assert 0.6 * p["step"] < p["data"] + p["preprocess"] + p["update"] < 1.6 * p["step"]
        modules = sum(p[f"forward.{m}"] for m in train.MODULES)
        if path != "compiled":  # labels inside the compiled losses are not recorded
            assert 0.5 * p["forward"] < modules < 1.6 * p["forward"]
        assert modules <= 1.6 * p["forward"]


def test_fast_rows_carry_their_ratio_to_the_plain_path(rows):
    fast = [r for r in rows if r["path"] != "plain"]
    assert fast and all(r["x_plain"] > 0 for r in fast if r["ms"] > 0)
