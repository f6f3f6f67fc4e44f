"""A miniature gstvla-demo: every command of the pipeline (record, annotate, three lerobot-train stages,
a DAgger round, lerobot-eval, DA-CoT accuracy and latency, gstvla-visualize) on a few episodes and steps,
so a broken link between them fails CI; and what it shows on the terminal."""

import json
import math
import os
import subprocess
from pathlib import Path

import numpy as np
import pytest
from paths import BIN


def test_miniature_demo_runs_every_step_and_writes_the_results(tmp_path):
    out = tmp_path / "demo"
    cmd = [
        str(BIN / "gstvla-demo"),
        f"--output_dir={out}",
        "--tasks=reach,pick_place",
        "--episodes=3",
        '--task_weights={"reach": 2}',  # cycle reach, reach, pick_place
        "--heldout_episodes=1",
        "--steps=[2,2,2]",
        "--batch_size=2",
        "--num_workers=0",  # a data worker's spawn costs 20 s of imports per stage, for 2 steps
        "--dagger_episodes=1",  # one episode driven by stage 3's policy, then 2 steps on the union
        "--dagger_steps=2",
        "--eval_episodes=1",
        "--episode_length=3",
        "--cot_frames=2",
        "--image_size=64",
        "--scene_fraction=0.5",  # stage 1 on the robot frames and as many rendered scene frames
        "--scenes=2",
    ]
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=1200)
    assert proc.returncode == 0, proc.stdout[-4000:] + proc.stderr[-4000:]
    # a quiet terminal: one progress bar per step (stderr) and the results table (stdout); the commands'
    # own output (and datasets' per-episode "Map:" bars) only in logs/
    assert "Map:" not in proc.stdout and "Map:" not in proc.stderr
    assert proc.stdout.strip() == (out / "results.md").read_text().strip()
    assert "[demo]" not in proc.stderr and "train_gstvla_s1: 100%" in proc.stderr.replace("\r", "\n")
    assert (out / "logs" / "record_train_raw.log").read_text().count("recording reach,pick_place") > 0
    results = json.loads((out / "results.json").read_text())
    assert (
        list(results["eval"]) == ["GST-VLA", "GST-VLA + DAgger"] and results["policy"] == "GST-VLA + DAgger"
    )
    for ev in results["eval"].values():
        assert set(ev) == {"reach", "pick_place", "overall"} and ev["overall"]["n_episodes"] == 2
    assert results["checkpoints"]["GST-VLA + DAgger"] == str(
        out / "train/gstvla_dagger/checkpoints/last/pretrained_model"
    )
    d = results["dacot_and_latency"]
    assert d["frames"] == 2 and 0 <= d["parse_frames"] <= 2
    # the parse rate counts only frames whose annotation has a thought; with none it is undefined
    assert (0.0 <= d["parse_rate"] <= 1.0) if d["parse_frames"] else math.isnan(d["parse_rate"])
    assert all(d["latency_ms"][k] > 0 for k in ("encode", "gst", "cot", "ode", "total"))
    losses = results["loss_terms"]  # the training objective on training and held-out frames
    assert set(losses) == {"train", "heldout"}
    assert all(t["frames"] > 0 and t["flow_loss"] > 0 and t["cot_loss"] > 0 for t in losses.values())
    for stage in (1, 2, 3):
        assert (out / f"train/gstvla_s{stage}/checkpoints/last/pretrained_model/model.safetensors").exists()
    assert (out / "eval/gst_vla/eval_info.json").exists() and (out / "eval/gst_vla_dagger/cot.jsonl").exists()
    assert Path(results["picture"]).stat().st_size > 10_000
    assert (
        "| GST-VLA |" in (out / "results.md").read_text()
        and "| heldout demonstrations |" in (out / "results.md").read_text()
        and (out / "loss_curves.png").stat().st_size > 10_000
    )
    assert set(results["training"]) == {"1", "2", "3", "3 + dagger"}
    assert results["training"]["2"]["final"]["cot_loss"] > 0 and results["training"]["3 + dagger"][
        "step"
    ] == [1, 2]
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    # the DAgger episode: reach (the task cycle's first), driven by stage 3 for at most the episode length,
    # labelled by the expert, annotated, and trained on after the three recorded demonstrations
    dagger = LeRobotDataset("local/dagger", root=out / "data" / "dagger")
    union = LeRobotDataset("local/train_dagger", root=out / "data" / "train_dagger")
    assert dagger.meta.total_episodes == 1 and 1 <= len(dagger) <= 3
    assert dagger.meta.episodes[0]["tasks"][0].startswith("move")
    assert union.meta.total_episodes == 4 and "observation.dacot" in union.meta.features
    dagger_cfg = out / "train/gstvla_dagger/checkpoints/last/pretrained_model/train_config.json"
    assert json.loads(dagger_cfg.read_text())["dataset"]["root"] == str(out / "data" / "train_dagger")

    stage1 = LeRobotDataset("local/stage1", root=out / "data" / "stage1")
    robot = LeRobotDataset("local/train", root=out / "data" / "train")
    tasks = [robot.meta.episodes[e]["tasks"][0] for e in range(robot.meta.total_episodes)]
    assert [t.split()[0] for t in tasks] == ["move", "move", "pick"]
    scene_frames = len(stage1) - len(robot)  # whole 8-frame scenes until they are half of the frames
    assert (
        len(robot) <= scene_frames < len(robot) + 8 and stage1.meta.total_episodes > robot.meta.total_episodes
    )
    train_cfg = out / "train/gstvla_s1/checkpoints/last/pretrained_model/train_config.json"
    assert json.loads(train_cfg.read_text())["dataset"]["root"] == str(out / "data" / "stage1")
    confidence = {r["quantity"]: r["value"] for r in results["confidence"]}
    assert confidence["episodes (success)"].endswith("of 2")
    # gstvla-compare measures the loss terms of a run whose results.json predates them: the demo's numbers
    from lerobot_gstvla.experiments.compare import load_run

    older = tmp_path / "older_run"
    older.mkdir()
    (older / "data").symlink_to(out / "data")
    (older / "results.json").write_text(json.dumps({k: v for k, v in results.items() if k != "loss_terms"}))
    row = load_run(older)
    assert math.isclose(row["flow_heldout"], losses["heldout"]["flow_loss"], rel_tol=1e-4)
    assert math.isclose(row["flow_train"], losses["train"]["flow_loss"], rel_tol=1e-4)


def test_train_log_parsing_reads_loss_terms_and_the_time_split(tmp_path):
    from lerobot_gstvla.scripts.demo_report import parse_train_log

    log = tmp_path / "train.log"
    log.write_text(
        "Training:  50%|#####| 1/2 [00:00<00:00,  4.29step/s]INFO 2026-12-16 14:03:42 ot_train.py:887 step:1 smpl:2 ep:0 "
        "epch:0.08 loss:1.768 grdn:12.775 lr:5.5e-04 data_s:0.056 prep_s:0.005 updt_s:0.171 step_s:0.233 smp/s:9 "
        "flow_loss:1.755 cot_loss:0.000 depth_loss:0.017 load_balance:1.195\n"
        "some other line\n"
        "INFO 2026-12-16 14:03:43 ot_train.py:887 step:1K smpl:2 ep:0 epch:0.17 loss:6.202 grdn:35.988 lr:1.0e-04 "
        "data_s:0.007 prep_s:0.004 updt_s:0.139 step_s:0.150 smp/s:13 flow_loss:6.188 cot_loss:0.000 depth_loss:0.014\n"
    )
    c = parse_train_log(log)
    assert c["step"] == [1, 2] and c["cot_loss"] == [0.0, 0.0] and c["updt_s"] == [0.171, 0.139]
    assert math.isclose(c["final"]["loss"], (1.768 + 6.202) / 2) and math.isclose(
        c["final"]["depth_loss"], 0.0155
    )
    assert c["median_s"] == {"data_s": 0.056, "updt_s": 0.171, "step_s": 0.233}  # the upper median of two
    # LeRobot prints 1100 and 1200 as "1K": the logging interval then gives the steps
    line = "INFO step:{} smpl:2 loss:1.0 data_s:0.01 updt_s:0.1 step_s:0.11 flow_loss:1.0 cot_loss:0.5 depth_loss:0.01"
    log.write_text("\n".join(line.format(s) for s in ("400", "800", "1K", "2K")) + "\n")  # every 400 steps
    assert parse_train_log(log)["step"] == [400, 800, 1200, 1600]


def test_the_demo_names_its_cameras_and_evaluation_seeds(tmp_path):
    """--cameras reaches every env command (one camera: the commands of old); --eval_seed the evaluation."""
    from lerobot_gstvla.scripts.demo import EVAL_SEED, Demo, DemoConfig

    one = Demo(DemoConfig(output_dir=str(tmp_path / "one")))
    assert (
        not [f for f in one.env_flags() if f.startswith("--env.cameras")] and one.cfg.eval_seed == EVAL_SEED
    )
    two = Demo(DemoConfig(output_dir=str(tmp_path / "two"), cameras=["front", "wrist"], eval_seed=700000))
    assert two.env_flags()[-1] == "--env.cameras=[front,wrist]" and two.cfg.eval_seed == 700000
    assert two.camera_flags() == [] and "--seed=1000" in two.train_flags(10, tmp_path)


def test_the_demo_trains_fewer_cameras_a_marked_goal_and_another_seed(tmp_path):
    """--policy_cameras: GST-VLA's --policy.cameras (JSON, as lerobot-train parses it next to --config_path)
    and ACT's copy of the recording keeps only those cameras' RGB; --goal_marker_radius reaches the env;
    --train_seed every lerobot-train; a camera that is not recorded is an error naming both flags."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_gstvla.keys import CameraKeys
    from lerobot_gstvla.scripts.demo import Demo, DemoConfig

    cfg = DemoConfig(
        output_dir=str(tmp_path / "d"),
        cameras=["front", "wrist"],
        policy_cameras=["front"],
        goal_marker_radius=0.05,
        train_seed=2,
    )
    demo = Demo(cfg)
    assert demo.camera_flags() == ['--policy.cameras=["front"]']
    assert demo.env_flags()[-2:] == ["--env.cameras=[front,wrist]", "--env.goal_marker_radius=0.05"]
    assert demo.train_flags(10, tmp_path)[-2] == "--seed=2"
    with pytest.raises(ValueError, match=r"--policy_cameras=\['side'\] names \['side'\].*--cameras"):
        DemoConfig(cameras=["front", "wrist"], policy_cameras=["side"])

    # ACT's training copy of a two-camera recording, for a policy of the front camera only
    front, wrist = CameraKeys("front"), CameraKeys("wrist")
    image = {"dtype": "image", "shape": (8, 8, 3), "names": ["height", "width", "channels"]}
    features = {
        front.image: image,
        wrist.image: image,
        front.depth: {"dtype": "float32", "shape": (8, 8, 1), "names": ["height", "width", "channels"]},
        "observation.state": {"dtype": "float32", "shape": (4,), "names": None},
        "action": {"dtype": "float32", "shape": (4,), "names": None},
    }
    ds = LeRobotDataset.create("local/train", fps=10, root=demo.out / "data" / "train", features=features)
    for _ in range(2):
        ds.add_frame(
            {
                front.image: np.zeros((8, 8, 3), np.uint8),
                wrist.image: np.zeros((8, 8, 3), np.uint8),
                front.depth: np.ones((8, 8, 1), np.float32),
                "observation.state": np.zeros(4, np.float32),
                "action": np.zeros(4, np.float32),
                "task": "reach",
            }
        )
    ds.save_episode()
    ds.finalize()
    demo.run = lambda name, cmd, done=None: demo.__dict__.setdefault("cmd", cmd)  # the command, not run
    demo.train_act()
    copy = LeRobotDataset("local/train_rgb_front", root=demo.out / "data" / "train_rgb_front")
    assert {k for k in copy.meta.features if k.startswith("observation.")} == {
        front.image,
        "observation.state",
    }
    assert f"--dataset.root={demo.out / 'data' / 'train_rgb_front'}" in demo.cmd and "--seed=2" in demo.cmd


def test_the_metaworld_suite_runs_the_same_pipeline(tmp_path):
    """--suite=metaworld: Meta-World's scripted policies recorded, annotated from the state, three stages,
    lerobot-eval per task, the difficulty groups beside the published rows."""
    pytest.importorskip("metaworld")
    out = tmp_path / "mw"
    cmd = [
        str(BIN / "gstvla-demo"),
        "--suite=metaworld",
        f"--output_dir={out}",
        "--tasks=reach-v3,drawer-close-v3",
        "--episodes=2",
        "--heldout_episodes=1",
        "--steps=[1,1,1]",
        "--batch_size=2",
        "--eval_episodes=1",
        "--episode_length=3",
        "--cot_frames=2",
        "--loss_frames=4",
        "--image_size=48",
    ]
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stdout[-4000:] + proc.stderr[-4000:]
    results = json.loads((out / "results.json").read_text())
    assert results["config"]["suite"] == "metaworld" and results["confidence"] == []
    ev = results["eval"]["GST-VLA"]
    assert set(ev) == {"reach-v3", "drawer-close-v3", "overall", "group easy", "average"}
    assert (
        ev["group easy"]["n_episodes"] == 2 and ev["average"]["pc_success"] == ev["group easy"]["pc_success"]
    )
    log = (out / "logs" / "annotate_train.log").read_text()
    assert "--locator=state" in log and "--camera=corner2" in log
    assert "| SmolVLA (0.45B) (published, all the group's tasks) | 82.5% | 57.3% |" in proc.stdout
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    train = LeRobotDataset("local/train", root=out / "data" / "train")
    assert "observation.dacot" in train.meta.features and train.meta.robot_type == "sawyer"


def test_success_by_task_pools_difficulty_groups_with_lerobots_interval():
    """Two tasks of easy (3/4 and 1/4) and one of hard (0/2): easy pooled 4/8 with its Wilson interval, the
    average the mean of the two groups' rates, as SmolVLA's Table 2 averages its groups."""
    from lerobot_gstvla.scripts.demo_report import success_by_task

    def task(name, successes):
        return {"task_group": name, "task_id": 0, "metrics": {"successes": successes}}

    def group(k, n):
        return {"pc_success": 100 * k / n, "n_episodes": n, "pc_success_ci95": [0, 100]}

    info = {
        "per_task": [task("a", [1, 1, 1, 0]), task("b", [1, 0, 0, 0]), task("c", [0, 0])],
        "per_group": {"a": group(3, 4), "b": group(1, 4), "c": group(0, 2)},
        "overall": group(4, 10),
    }
    out = success_by_task(info, {"easy": ("a", "b"), "hard": ("c",), "medium": ("d",)})
    assert out["group easy"]["pc_success"] == 50.0 and out["group easy"]["n_episodes"] == 8
    # Wilson 95 % for 4 of 8: centre (0.5 + 1.92 / 8) / (1 + 3.84 / 8) = 0.5, half-width 0.285
    lo, hi = out["group easy"]["ci95"]
    assert abs(lo - 21.5) < 0.1 and abs(hi - 78.5) < 0.1
    assert out["group hard"]["pc_success"] == 0.0 and "group medium" not in out
    assert out["average"]["pc_success"] == 25.0 and out["overall"]["pc_success"] == 40.0
