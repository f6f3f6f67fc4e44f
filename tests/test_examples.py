"""Every script of examples/ runs offline as a user would run it (a subprocess) and prints what it promises."""

import os
import subprocess
import sys
from pathlib import Path

import pytest
from PIL import Image

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"
TIMEOUT_S = 240  # each runs in well under a minute alone; the margin is for a loaded 2-core CI machine


def run(script: str, *args: str) -> str:
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "OMP_NUM_THREADS": "1", "MUJOCO_GL": "egl"}
    done = subprocess.run(
        [sys.executable, str(EXAMPLES / script), *args],
        cwd=EXAMPLES.parent,
        env=env,
        capture_output=True,
        text=True,
        timeout=TIMEOUT_S,
    )
    assert done.returncode == 0, f"{script} failed:\n{done.stdout[-3000:]}\n{done.stderr[-3000:]}"
    return done.stdout


def test_every_example_is_tested():
    assert sorted(p.name for p in EXAMPLES.glob("[0-9]*.py")) == [
        "01_build_policy.py",
        "02_inference.py",
        "03_train.py",
        "04_draw_field.py",
    ]


def test_build_policy_prints_parameter_counts_of_both_presets():
    out = run("01_build_policy.py")
    assert "tiny preset, stage 1" in out and "optimizer group heads" in out
    paper = out.split("paper preset (meta device):")[1]
    counts = {line.split()[0]: float(line.split()[1]) for line in paper.strip().splitlines()}
    assert 400 < counts["semantic_encoder"] < 430  # SigLIP So400m vision tower
    assert counts["total"] == pytest.approx(sum(v for k, v in counts.items() if k != "total"), abs=0.05)


def test_inference_prints_an_action_chunk_and_the_dacot(tmp_path):
    out = run("02_inference.py", "--root", str(tmp_path / "data"))
    assert "action chunk (1, 10, 4)" in out and "generated DA-CoT:" in out
    assert "annotation: target centroid: (" in out


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    root = tmp_path_factory.mktemp("train")
    out = run("03_train.py", "--steps", "6", "--root", str(root / "data"), "--output_dir", str(root / "ckpt"))
    return root, out


def test_training_reports_every_loss_and_saves_a_checkpoint(trained):
    root, out = trained
    assert "step   1  loss" in out and "cot_loss" in out and "depth_loss" in out and "6 steps in" in out
    saved = {p.name for p in (root / "ckpt").iterdir()}
    assert {"config.json", "model.safetensors", "policy_preprocessor.json"} <= saved


def test_draw_field_writes_the_png_from_the_trained_checkpoint(trained, tmp_path):
    root, _ = trained
    png = tmp_path / "field.png"
    out = run(
        "04_draw_field.py",
        "--root",
        str(tmp_path / "data"),
        "--policy_path",
        str(root / "ckpt"),
        "--out",
        str(png),
    )
    assert "64 valid Gaussians on a 8x8 patch grid" in out
    assert Image.open(png).size == (1600, 1000)
