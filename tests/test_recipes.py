"""The two worked recipes of docs/own_data.md, end to end, on small datasets in the exact layouts users
have (tests/lerobot_layouts.py: written with LeRobot's own functions), with the recipes' commands:

1. SO-101 follower + RealSense: K from an ``rs-enumerate-devices -c`` dump (``gstvla-intrinsics``), the
   end-effector path added with LeRobot's ``add_features``, ``gstvla-annotate`` with the detector locator
   (a tiny random OWLv2 folder), ``lerobot-train`` stages 1 -> 2 -> 3, then the checkpoint on a robot
   observation dict through the functions ``lerobot-rollout`` calls (its feature aggregation,
   ``build_dataset_frame``, LeRobot's synchronous inference engine).
2. LeRobot's LIBERO layout: ``lerobot-train`` stage 1 with the depth expert (a tiny random Depth Anything
   folder, loaded by path) and K from agentview's field of view, then ``lerobot-eval`` on
   ``--env.type=gstvla_libero``.

``lerobot-train`` and ``lerobot-eval`` run as subprocesses; ``gstvla-intrinsics`` and ``gstvla-annotate``
parse the same command lines in this process (their draccus entry points; a subprocess would spend
15-20 s importing LeRobot each)."""

from __future__ import annotations

import contextlib
import io
import json
import math
import re
import sys
from types import SimpleNamespace
from unittest.mock import patch

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from lerobot_layouts import (
    BOX_MM,
    SO101_MOTORS,
    TABLE_MM,
    add_end_effector_poses,
    box_scene,
    libero_dataset,
    so101_realsense_dataset,
)
from paths import BIN, REPO
from tiny_models import TINY_DEPTH

import lerobot_policy_gstvla  # noqa: F401  (registers the policy, as LeRobot's plugin discovery does)

# A 640 x 480 RealSense stored at a tenth of its size (same 4:3 aspect): K is rescaled by 0.1.
H, W = 48, 64
SO101_REPO = "local/so101_realsense"
LIBERO_REPO, LIBERO_SIZE = "local/libero_layout", 32
COMMON = ["--steps=2", "--batch_size=2", "--num_workers=0", "--save_freq=2", "--log_freq=1"]
TASK = "pick up the red cube"

# `rs-enumerate-devices -c` of a D435 (fields tab-separated as the tool prints them): Color 640x480 is
# fx 615.25, fy 615.5, ppx 321.75, ppy 241.5; the depth imager has its own K and sits 14.7 mm away.
D435_COLOR_640 = (615.25, 615.5, 321.75, 241.5)


def _rs_block(stream: str, w: int, h: int, formats: str, fx: float, fy: float, ppx: float, ppy: float) -> str:
    def line(label: str, value) -> str:
        return f"{label:<14}\t{value}\n"

    fov = f"{math.degrees(2 * math.atan(w / (2 * fx))):.4g} x {math.degrees(2 * math.atan(h / (2 * fy))):.4g}"
    return (
        f' Intrinsic of "{stream}" / {w}x{h} / {{{formats}}}\n'
        + "".join(
            line(label, value)
            for label, value in (
                ("  Width: ", w),
                ("  Height: ", h),
                ("  PPX: ", f"{ppx:.15g}"),
                ("  PPY: ", f"{ppy:.15g}"),
                ("  Fx: ", f"{fx:.15g}"),
                ("  Fy: ", f"{fy:.15g}"),
                ("  Distortion: ", "Brown Conrady" if stream == "Depth" else "Inverse Brown Conrady"),
                ("  Coeffs: ", "0  \t0  \t0  \t0  \t0  "),
                ("  FOV (deg): ", fov),
            )
        )
        + "\n"
    )


D435_DUMP = (
    "Device info: \n"
    + "".join(
        f"    {k:<30}: \t{v}\n"
        for k, v in (
            ("Name", "Intel RealSense D435"),
            ("Serial Number", "817612070456"),
            ("Firmware Version", "5.16.0.1"),
            ("Usb Type Descriptor", "3.2"),
            ("Product Line", "D400"),
        )
    )
    + "\nIntrinsic Parameters:\n\n"
    + _rs_block("Depth", 640, 480, "Z16", 382.5, 382.5, 320.25, 238.75)
    + _rs_block("Color", 640, 480, "RGB8/Y16/BGRA8/RGBA8/BGR8/YUYV", *D435_COLOR_640)
    + _rs_block("Color", 1280, 720, "RGB8/Y16/BGRA8/RGBA8/BGR8/YUYV", 922.875, 923.25, 642.625, 362.25)
    + "\nExtrinsic Parameters:\n"
    + 'Extrinsic from "Depth"\t  To\t  "Color" :\n'
    + " Rotation Matrix:\n   0.99998      -0.00493      0.00345\n   0.00494       0.99998     -0.00279\n"
    + "  -0.00344       0.00281      0.99999\n\n Translation Vector: 0.0147  0.000112  0.000371  \n\n"
)


def run_entry_point(entry, argv: list[str]) -> str:
    """A gstvla-* command line parsed by its draccus entry point in this process; returns its stdout."""
    out = io.StringIO()
    with patch.object(sys, "argv", ["gstvla", *argv]), contextlib.redirect_stdout(out):
        entry()
    return out.getvalue()


def logged_losses(log: str) -> list[dict[str, float]]:
    """The per-step losses lerobot-train logs (``step:N ... loss:x ... cot_loss:y ...``)."""
    steps = []
    for line in log.splitlines():
        m = re.search(r"\bstep:(\d+) .*", line)
        if m and " loss:" in line:
            values = dict(re.findall(r"\b(loss|flow_loss|cot_loss|depth_loss):(\S+)", line))
            steps.append({"step": int(m.group(1)), **{k: float(v) for k, v in values.items()}})
    return steps


# --- tiny models saved to folders, loaded by path as a Hub name would be -------------------------------


@pytest.fixture(scope="module")
def tiny_owlv2(tmp_path_factory) -> str:
    """An OWLv2 with random weights and a word-level tokenizer (as tests/test_locators.py builds it)."""
    from tokenizers import Tokenizer, models, pre_tokenizers
    from transformers import (
        Owlv2Config,
        Owlv2ForObjectDetection,
        Owlv2ImageProcessor,
        Owlv2Processor,
        PreTrainedTokenizerFast,
    )

    words = ["<unk>", "<pad>", "<s>", "</s>", "red", "blue", "cube", "purple", "target"]
    tok = Tokenizer(models.WordLevel({w: i for i, w in enumerate(words)}, unk_token="<unk>"))
    tok.pre_tokenizer = pre_tokenizers.Whitespace()
    tokenizer = PreTrainedTokenizerFast(
        tokenizer_object=tok, unk_token="<unk>", pad_token="<pad>", bos_token="<s>", eos_token="</s>"
    )
    text = {"vocab_size": len(words), "hidden_size": 32, "intermediate_size": 64, "num_hidden_layers": 1}
    text |= {"num_attention_heads": 2, "max_position_embeddings": 16, "pad_token_id": 1}
    text |= {"bos_token_id": 2, "eos_token_id": 3}
    vision = {"hidden_size": 32, "intermediate_size": 64, "num_hidden_layers": 1, "num_attention_heads": 2}
    vision |= {"image_size": 64, "patch_size": 16}
    torch.manual_seed(0)
    folder = tmp_path_factory.mktemp("owlv2")
    Owlv2ForObjectDetection(
        Owlv2Config(text_config=text, vision_config=vision, projection_dim=32)
    ).save_pretrained(folder)
    Owlv2Processor(
        image_processor=Owlv2ImageProcessor(size={"height": 64, "width": 64}), tokenizer=tokenizer
    ).save_pretrained(folder)
    return str(folder)


@pytest.fixture(scope="module")
def tiny_depth_anything(tmp_path_factory) -> str:
    """Depth Anything V2 (metric) architecture, random weights (the stand-in for
    depth-anything/Depth-Anything-V2-Metric-Indoor-Large-hf)."""
    from transformers import AutoModelForDepthEstimation, DepthAnythingConfig

    torch.manual_seed(0)
    folder = tmp_path_factory.mktemp("depth_anything")
    AutoModelForDepthEstimation.from_config(DepthAnythingConfig(**TINY_DEPTH)).save_pretrained(folder)
    return str(folder)


# --- recipe 1: SO-101 follower + RealSense -------------------------------------------------------------


@pytest.fixture(scope="module")
def so101(tmp_path_factory, tiny_owlv2, run_cli) -> SimpleNamespace:
    """The recipe's commands, in order, on a 2-episode recording of 10 frames."""
    from lerobot_gstvla.scripts.annotate import annotate
    from lerobot_gstvla.scripts.attach_intrinsics import main_config as intrinsics

    tmp = tmp_path_factory.mktemp("so101")
    recorded = tmp / "so101"
    so101_realsense_dataset(recorded, repo_id=SO101_REPO)  # as lerobot-record writes it
    (tmp / "rs.txt").write_text(D435_DUMP)
    k_line = run_entry_point(
        intrinsics,
        [f"--dataset.root={recorded}", f"--dataset.repo_id={SO101_REPO}", "--camera=front"]
        + [f"--realsense={tmp / 'rs.txt'}"],
    )
    with_ee = tmp / "so101_ee"
    add_end_effector_poses(recorded, with_ee, SO101_REPO)
    annotated = tmp / "so101_dacot"
    annotate_line = run_entry_point(
        annotate,
        [f"--dataset.root={with_ee}", f"--dataset.repo_id={SO101_REPO}", f"--output_root={annotated}"]
        + ["--camera=front", "--locator=detector", f"--detector.name={tiny_owlv2}"]
        + ["--demo.ee_key=demo.ee_pose", "--demo.ee_frame=world"]
        + ["--demo.extrinsics_key=demo.camera_extrinsics.front"],
    )
    data = [f"--dataset.repo_id={SO101_REPO}", f"--dataset.root={annotated}"]
    ckpts, logs = {}, {}
    for stage in (1, 2, 3):
        policy = [f"--config_path={REPO / f'policies_config/tiny_stage{stage}.json'}"]
        if stage > 1:
            policy += [f"--policy.path={ckpts[stage - 1]}", f"--policy.stage={stage}"]
        out = tmp / f"s{stage}"
        logs[stage] = run_cli([BIN / "lerobot-train", *policy, *data, *COMMON, f"--output_dir={out}"])
        ckpts[stage] = out / "checkpoints" / "last" / "pretrained_model"
    return SimpleNamespace(
        recorded=recorded,
        annotated=annotated,
        k_line=k_line,
        annotate_line=annotate_line,
        ckpts=ckpts,
        logs=logs,
    )


# K of the stored 64 x 48 images: the D435's Color 640x480 block scaled by 0.1 on both axes.
SO101_K = [[61.525, 0.0, 32.175], [0.0, 61.55, 24.15], [0.0, 0.0, 1.0]]


def test_so101_recipe_attaches_k_annotates_and_trains_three_stages(so101):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_gstvla.dacot.schema import SLICES
    from lerobot_gstvla.scripts.annotate import THOUGHT_COLUMNS

    # gstvla-intrinsics: the exact-size Color block, rescaled 640x480 -> 64x48, into meta/info.json
    assert (
        "front (64x48): K = [[61.525, 0, 32.175], [0, 61.55, 24.15], [0, 0, 1]] from realsense rs.txt Color"
        in (so101.k_line)
    )
    info = json.loads((so101.recorded / "meta" / "info.json").read_text())["features"]
    np.testing.assert_allclose(info["observation.images.front"]["info"]["camera.intrinsics"], SO101_K)
    assert "camera.depth_scale" not in info["observation.images.front_depth"]["info"]  # a D435 counts mm

    # gstvla-annotate: the end-effector path gives c4 on every frame; c1 and c3 need the detector's box
    # on the object (random weights: none), c2 needs c1 too. The instruction names no place, so
    # object_to_target is never valid.
    assert "c4 20/20" in so101.annotate_line
    ds = LeRobotDataset(SO101_REPO, root=so101.annotated)
    valid = np.stack(ds.hf_dataset.with_format("numpy")["observation.dacot_valid"])
    has = {th: valid[:, cols].all(1) for th, cols in THOUGHT_COLUMNS.items()}
    assert has["c4"].all() and not (has["c2"] & ~has["c1"]).any() and not (has["c3"] & ~has["c1"]).any()
    assert not valid[:, SLICES["object_to_target"]].any()
    counts = ", ".join(f"{th} {int(v.sum())}/20" for th, v in has.items())
    assert f"frames with each thought valid: {counts}" in so101.annotate_line
    # the waypoints by hand: pre-grasp, grasp, retract at frames 4, 7, 9 of EE_DESCENT_M; from frame 0
    # the base-frame drop of 0.031 / 0.051 / 0.061 m is +z in the down-looking camera, no rotation
    first = ds[0]["observation.dacot"].numpy()
    for name, dz in (("pre_grasp", 0.031), ("grasp", 0.051), ("retract", 0.061)):
        np.testing.assert_allclose(first[SLICES[name]], [0, 0, dz, 0, 0, 0], atol=1e-6)
    # K and the depth-map flag survive the rewrite; the depth is still LeRobot's uint16 mm video
    feats = ds.meta.features
    np.testing.assert_allclose(feats["observation.images.front"]["info"]["camera.intrinsics"], SO101_K)
    assert feats["observation.images.front_depth"]["info"]["depth_unit"] == "mm"
    assert ds.meta.depth_keys == ["observation.images.front_depth"]

    for stage in (1, 2, 3):
        losses = logged_losses(so101.logs[stage])
        assert [s["step"] for s in losses] == [1, 2]
        assert all(math.isfinite(v) for s in losses for v in s.values())
        # stage 1 has no CoT loss; stages 2 and 3 learn the c4 text
        assert all((s["cot_loss"] > 0) == (stage > 1) for s in losses)
        config = json.loads((so101.ckpts[stage] / "config.json").read_text())
        assert config["stage"] == stage and config["depth_unit"] == "auto"
        np.testing.assert_allclose(config["intrinsics"]["front"], SO101_K)  # the checkpoint carries K
        assert sorted(config["input_features"]) == [
            "observation.images.front",
            "observation.images.front_depth",
            "observation.state",
        ]


def test_so101_checkpoint_acts_on_a_robot_observation(so101):
    """What lerobot-rollout (--inference.type=sync) does each tick, with a plain dict as
    SOFollower.get_observation() returns it for a RealSense with use_depth: RGB uint8 (H, W, 3), depth
    uint16 millimetres (H, W, 1) from read_latest_depth(), joints as floats."""
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.inference.sync import SyncInferenceEngine
    from lerobot.policies import prepare_observation_for_inference
    from lerobot.policies.factory import make_pre_post_processors
    from lerobot.rollout.context import (
        _aggregate_rollout_features,
        _feature_spec,
        _load_pretrained_policy,
        _resolve_robot_processors,
    )
    from lerobot.utils.constants import OBS_STR
    from lerobot.utils.feature_utils import build_dataset_frame

    path = so101.ckpts[3]
    cfg = PreTrainedConfig.from_pretrained(path)  # RolloutConfig.__post_init__ with --policy.path
    cfg.pretrained_path, cfg.device = path, "cpu"
    policy = _load_pretrained_policy(cfg).to("cpu").eval()
    processors = _resolve_robot_processors(None, None, None)  # the default robot pipelines
    motors = {f"{m}.pos": float for m in SO101_MOTORS}
    robot_features = {**motors, "front": (H, W, 3), "front_depth": (H, W, 1)}  # SOFollower's, use_depth
    features = _aggregate_rollout_features(processors, motors, robot_features, use_videos=True)
    assert features["observation.images.front_depth"]["info"]["is_depth_map"] is True
    pre, post = make_pre_post_processors(
        policy_cfg=cfg,
        pretrained_path=path,
        preprocessor_overrides={
            "device_processor": {"device": "cpu"},
            "rename_observations_processor": {"rename_map": {}},
        },
    )

    rgb, depth_mm, box = box_scene(H, W, t=0, episode=0)
    raw = {m: 0.1 * i for i, m in enumerate(motors)} | {
        "front": rgb,
        "front_depth": np.round(depth_mm).astype(np.uint16)[..., None],
    }
    obs = processors.robot_observation_processor(raw)
    frame = build_dataset_frame(features, obs, prefix=OBS_STR)
    # the depth frame reaches the policy intact: uint16 (H, W, 1), the robot's own array
    assert sorted(frame) == [
        "observation.images.front",
        "observation.images.front_depth",
        "observation.state",
    ]
    assert frame["observation.images.front_depth"].dtype == np.uint16
    np.testing.assert_array_equal(frame["observation.images.front_depth"], raw["front_depth"])

    # what the model sees: metric depth (mm read as such by depth_unit=auto), resized nearest-exact to
    # the model's square input, K of the checkpoint rescaled to it
    batch = prepare_observation_for_inference(dict(frame), torch.device("cpu"), TASK, "so101_follower")
    assert batch["observation.images.front_depth"].dtype == torch.uint16
    assert tuple(batch["observation.images.front_depth"].shape) == (1, 1, H, W)
    seen = pre(batch)
    S = cfg.encoder.image_size
    depth = seen["observation.images.front_depth"]
    metres = torch.from_numpy(depth_mm / 1000.0).float()[None, None]  # the invalid band stays 0
    torch.testing.assert_close(depth, F.interpolate(metres, size=(S, S), mode="nearest-exact"))
    rows, cols = box
    centre = (((rows.start + rows.stop) // 2 + 0.5) * S / H, ((cols.start + cols.stop) // 2 + 0.5) * S / W)
    assert depth[0, 0, int(centre[0]), int(centre[1])] == pytest.approx(BOX_MM / 1000)
    assert depth[0, 0, S - 1, 0] == pytest.approx(TABLE_MM / 1000) and (depth[0, 0, 0] == 0).all()
    scale = torch.tensor([[S / W], [S / H], [1.0]])
    torch.testing.assert_close(seen["observation.intrinsics.front"][0], torch.tensor(SO101_K) * scale)

    # the engine lerobot-rollout builds for --inference.type=sync: one action for the six joints
    engine = SyncInferenceEngine(policy, pre, post, features, list(motors), TASK, "cpu", "so101_follower")
    action = engine.get_action(frame)
    assert tuple(action.shape) == (6,) and torch.isfinite(action).all()
    sent = processors.robot_action_processor(
        ({k: float(v) for k, v in zip(motors, action, strict=True)}, raw)
    )
    assert list(sent) == list(motors)

    # --inference.type=remote: lerobot-rollout declares each served feature from the robot's dataset
    # feature (rollout/context.py _feature_spec), every camera as an HWC uint8 RGB image: a depth map
    # is refused before the first request
    rgb_spec = _feature_spec("observation.images.front", features["observation.images.front"], "so101-rgbd")
    assert (rgb_spec.kind, rgb_spec.dtype, rgb_spec.shape) == ("rgb", "uint8", (H, W, 3))
    with pytest.raises(ValueError, match=r"front_depth': RGB features need HWC uint8 with three channels"):
        _feature_spec(
            "observation.images.front_depth", features["observation.images.front_depth"], "so101-rgbd"
        )


# --- recipe 2: LeRobot's LIBERO datasets ----------------------------------------------------------------


def test_libero_stage1_with_the_depth_expert_then_lerobot_eval(tmp_path, tiny_depth_anything, run_cli):
    root = tmp_path / "libero"
    libero_dataset(root, size=LIBERO_SIZE, repo_id=LIBERO_REPO)
    # agentview's MuJoCo fovy 45 deg: f = (H / 2) / tan(22.5 deg), 309.02 px at 256, 38.63 px at 32
    f = (LIBERO_SIZE / 2) / math.tan(math.radians(22.5))
    assert 256 / 2 / math.tan(math.radians(22.5)) == pytest.approx(309.0193, abs=1e-4)
    # LeRobot's LIBERO images are the upright view mirrored left-right (u' = W - u): fx < 0, as the
    # gstvla_libero env's own per-frame K (envs/libero.py: libero_intrinsics(..., "lerobot"))
    K = [[-f, 0.0, LIBERO_SIZE / 2], [0.0, f, LIBERO_SIZE / 2], [0.0, 0.0, 1.0]]
    log = run_cli(
        [
            BIN / "lerobot-train",
            f"--config_path={REPO / 'policies_config/tiny_stage1.json'}",
            f"--dataset.repo_id={LIBERO_REPO}",
            f"--dataset.root={root}",
            "--policy.camera=image",
            "--policy.encoder.depth_source=expert",
            f"--policy.encoder.depth_name={tiny_depth_anything}",
            f"--policy.intrinsics={json.dumps({'image': K})}",
            *COMMON,
            f"--output_dir={tmp_path / 's1'}",
        ]
    )
    losses = logged_losses(log)
    assert [s["step"] for s in losses] == [1, 2]
    assert all(math.isfinite(v) for s in losses for v in s.values())
    assert all("depth_loss" in s for s in losses)  # the GST renders the expert's depth (L_depth)
    ckpt = tmp_path / "s1" / "checkpoints" / "last" / "pretrained_model"
    config = json.loads((ckpt / "config.json").read_text())
    assert config["camera"] == "image" and config["encoder"]["depth_source"] == "expert"
    assert config["encoder"]["depth_name"] == tiny_depth_anything
    np.testing.assert_allclose(config["intrinsics"]["image"], K)
    assert sorted(config["input_features"]) == [
        "observation.images.image",
        "observation.images.wrist_image",
        "observation.state",
    ]

    # lerobot-eval on the LIBERO env: its wrist camera is image2; its per-frame K is the one trained with,
    # and its rendered depth is not read by a policy whose depth comes from the expert
    out = tmp_path / "eval"
    rename = {"observation.images.image2": "observation.images.wrist_image"}
    run_cli(
        [
            BIN / "lerobot-eval",
            f"--policy.path={ckpt}",
            "--env.type=gstvla_libero",
            "--env.task=libero_object",
            "--env.task_ids=[0]",
            "--env.episode_length=3",
            f"--env.observation_height={LIBERO_SIZE}",
            f"--env.observation_width={LIBERO_SIZE}",
            "--env.wrist_camera=true",
            f"--rename_map={json.dumps(rename)}",
            "--eval.n_episodes=1",
            "--eval.batch_size=1",
            f"--output_dir={out}",
        ]
    )
    info = json.loads((out / "eval_info.json").read_text())
    assert info["per_group"]["libero_object"]["n_episodes"] == 1
    assert info["overall"]["n_episodes"] == 1 and 0.0 <= info["overall"]["pc_success"] <= 100.0


# --- recipe 3: LeRobot's Meta-World dataset as published (lerobot/metaworld_mt50) -----------------------


def test_metaworld_hub_layout_trains_three_stages_then_lerobot_eval(tmp_path, tiny_depth_anything, run_cli):
    """One camera observation.image, no depth, no K: the camera renamed with LeRobot's dataset tools, K
    from corner2's 60-degree field of view (gstvla-intrinsics), depth from the expert, the three stages
    without DA-CoT targets (the Hub data holds no goal: Meta-World's observation zeroes it), then
    lerobot-eval on gstvla_metaworld."""
    pytest.importorskip("metaworld")
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot_layouts import metaworld_mt50_dataset

    from lerobot_gstvla.data.writer import rename_feature
    from lerobot_gstvla.scripts.attach_intrinsics import main as intrinsics_main

    size = 48
    hub = metaworld_mt50_dataset(tmp_path / "metaworld_mt50", size=size)
    root = tmp_path / "mt50_corner2"
    renamed = rename_feature(
        hub, "observation.image", "observation.images.corner2", root, "local/mt50_corner2"
    )
    assert "observation.image" not in renamed.meta.features
    np.testing.assert_array_equal(renamed[13]["observation.images.corner2"], hub[13]["observation.image"])
    run_entry_point(intrinsics_main, [f"--dataset.root={root}", "--camera=corner2", "--fov=60"])
    K = LeRobotDataset("local/mt50_corner2", root=root).meta.features["observation.images.corner2"]["info"]
    f = (size / 2) / math.tan(math.radians(30))  # 41.57 px at 48, 415.69 at 480
    np.testing.assert_allclose(K["camera.intrinsics"], [[f, 0, 24], [0, f, 24], [0, 0, 1]], atol=1e-4)

    data = ["--dataset.repo_id=local/mt50_corner2", f"--dataset.root={root}"]
    prev = None
    for stage in (1, 2, 3):
        policy = (
            [
                "--policy.encoder.depth_source=expert",
                f"--policy.encoder.depth_name={tiny_depth_anything}",
                "--policy.reasoning.use_cot=false",
            ]
            if prev is None
            else [f"--policy.path={prev}", f"--policy.stage={stage}"]
        )
        log = run_cli(
            [
                BIN / "lerobot-train",
                f"--config_path={REPO / f'policies_config/tiny_stage{stage}.json'}",
                *data,
                *policy,
                *COMMON,
                f"--output_dir={tmp_path / f's{stage}'}",
            ]
        )
        losses = logged_losses(log)
        assert [s["step"] for s in losses] == [1, 2] and all(math.isfinite(s["loss"]) for s in losses)
        prev = tmp_path / f"s{stage}" / "checkpoints" / "last" / "pretrained_model"
    config = json.loads((prev / "config.json").read_text())
    assert config["stage"] == 3 and config["reasoning"]["use_cot"] is False
    np.testing.assert_allclose(config["intrinsics"]["corner2"], K["camera.intrinsics"], atol=1e-4)
    assert "observation.environment_state" not in config["input_features"]

    out = tmp_path / "eval"
    run_cli(
        [
            BIN / "lerobot-eval",
            f"--policy.path={prev}",
            "--env.type=gstvla_metaworld",
            "--env.task=push-v3",
            f"--env.observation_height={size}",
            f"--env.observation_width={size}",
            "--env.episode_length=3",
            "--eval.n_episodes=1",
            "--eval.batch_size=1",
            f"--output_dir={out}",
        ]
    )
    info = json.loads((out / "eval_info.json").read_text())
    assert info["per_group"]["push-v3"]["n_episodes"] == 1
