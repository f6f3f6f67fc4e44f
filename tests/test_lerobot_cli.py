"""The real LeRobot commands on the tiny preset: lerobot-train stages 1 -> 2 -> 3 (each from the
previous checkpoint), lerobot-eval on the gstvla_fetch env (one task, several tasks, another image
size than the checkpoint's), the Hub push through LeRobot's publishing path with the Hub patched,
DDP under torchrun and the accelerate launch of the README."""

from __future__ import annotations

import json
import math
import re
import shutil
import sys
from pathlib import Path
from types import SimpleNamespace
from unittest.mock import patch

import pytest
import torch
from paths import BIN, REPO
from safetensors.torch import load_file
from synthetic_data import ACTION_DIM

import lerobot_policy_gstvla  # noqa: F401
from lerobot_gstvla.policy.modeling_gstvla import GSTVLAPolicy

COMMON = ["--steps=2", "--batch_size=2", "--num_workers=0", "--save_freq=2", "--log_freq=1"]


@pytest.fixture(scope="module")
def dataset(synthetic_root) -> Path:
    return synthetic_root


@pytest.fixture(scope="module")
def checkpoints(dataset, tmp_path_factory, run_cli) -> dict[int, Path]:
    out = tmp_path_factory.mktemp("runs")
    data = ["--dataset.repo_id=local/synthetic_rgbd", f"--dataset.root={dataset}"]
    ckpts = {}
    for stage in (1, 2, 3):
        if stage == 1:
            policy = [f"--config_path={REPO / 'policies_config/tiny_stage1.json'}"]
        else:
            policy = [
                f"--config_path={REPO / f'policies_config/tiny_stage{stage}.json'}",
                f"--policy.path={ckpts[stage - 1]}",
                f"--policy.stage={stage}",
            ]
        log = run_cli(
            [str(BIN / "lerobot-train"), *policy, *data, *COMMON, f"--output_dir={out / f's{stage}'}"]
        )
        assert "cot_loss:0.000" in log if stage == 1 else "cot_loss:0.000" not in log
        ckpts[stage] = out / f"s{stage}" / "checkpoints" / "last" / "pretrained_model"
    return ckpts


def test_each_stage_checkpoint_reloads_bit_identically(checkpoints):
    for stage, path in checkpoints.items():
        assert json.loads((path / "config.json").read_text())["stage"] == stage
        saved = load_file(path / "model.safetensors")
        policy = GSTVLAPolicy.from_pretrained(path)
        state = policy.state_dict()
        assert set(saved) <= set(state)
        assert all(torch.equal(saved[k], state[k]) for k in saved)
        for f in ("policy_preprocessor.json", "policy_postprocessor.json", "train_config.json"):
            assert (path / f).exists(), f


def test_stages_train_what_the_stage_table_says(checkpoints):
    s1, s2, s3 = (load_file(checkpoints[s] / "model.safetensors") for s in (1, 2, 3))
    lm_base = [
        k
        for k in s1
        if k.startswith("model.reasoning.lm.")
        and "lora_" not in k
        and ".cross_attn." not in k
        and not k.endswith(".gate")
    ]
    lora = [k for k in s1 if "lora_B" in k and ".projector." not in k]
    gst = [k for k in s1 if k.startswith("model.gst.")]
    assert lm_base and lora and gst
    # the frozen encoder's wheel weights are rebuilt at load time, never copied into a checkpoint
    assert not any(k.startswith("model.semantic_encoder.") for s in (s1, s2, s3) for k in s)

    def same(a, b, keys):
        return all(torch.equal(a[k], b[k]) for k in keys)

    # stage 2: LoRA trains; the tiny preset's LM has random weights, so its base trains too (stage2_train_lm_base)
    assert not same(s1, s2, lora) and not same(s1, s2, lm_base)
    assert not same(s2, s3, lm_base)  # stage 3: everything but the encoders
    assert not same(s1, s2, gst) and not same(s2, s3, gst)


def test_reloaded_checkpoint_gives_identical_actions_for_a_fixed_noise(checkpoints, dataset):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.processor import PolicyProcessorPipeline

    path = checkpoints[3]
    ds = LeRobotDataset("local/synthetic_rgbd", root=dataset, depth_output_unit="m")
    raw = next(iter(torch.utils.data.DataLoader(ds, batch_size=2)))
    noise = torch.randn(2, 10, ACTION_DIM, generator=torch.Generator().manual_seed(0))
    actions = []
    for _ in range(2):
        pre = PolicyProcessorPipeline.from_pretrained(path, config_filename="policy_preprocessor.json")
        policy = GSTVLAPolicy.from_pretrained(path)
        actions.append(policy.predict_action_chunk(pre(raw), noise=noise))
    assert torch.equal(*actions)


def test_lerobot_eval_runs_several_tasks_at_another_image_size(checkpoints, tmp_path, run_cli):
    """Trained on 64 px frames, evaluated on two tasks rendered at 96 px in one call: the checkpoint's
    DA-CoT targets are not input features, and the preprocessor resizes RGB and depth and rescales K."""
    out = tmp_path / "eval"
    run_cli(
        [
            str(BIN / "lerobot-eval"),
            f"--policy.path={checkpoints[3]}",
            "--env.type=gstvla_fetch",
            "--env.task=reach,push",
            "--env.observation_height=96",
            "--env.observation_width=96",
            "--env.episode_length=3",
            "--eval.n_episodes=2",
            "--eval.batch_size=2",
            "--eval.use_async_envs=false",
            "--seed=7",
            f"--policy.cot_log={out / 'cot.jsonl'}",
            f"--output_dir={out}",
        ]
    )
    info = json.loads((out / "eval_info.json").read_text())
    assert set(info["per_group"]) == {"reach", "push"} and info["overall"]["n_episodes"] == 4
    assert 0.0 <= info["overall"]["pc_success"] <= 100.0
    assert (
        "observation.dacot" not in json.loads((checkpoints[3] / "config.json").read_text())["input_features"]
    )
    # every generated DA-CoT was logged (2 rollouts of 2 envs, one per step of 3); gstvla-confidence
    # joins the first of each episode with its outcome and the simulator's c1 at that seed's reset
    logged = [json.loads(line) for line in (out / "cot.jsonl").read_text().splitlines()]
    assert len({(e["rollout"], e["row"]) for e in logged}) == 4 and all(
        0 <= e["confidence"] <= 1 for e in logged
    )
    run_cli(
        [
            sys.executable,
            "-m",
            "lerobot_gstvla.experiments.cot_success",
            f"--eval_dir={out}",
            "--env.type=gstvla_fetch",
            "--env.task=reach,push",
            "--seed=7",
            "--batch_size=2",
        ]
    )
    report = json.loads((out / "confidence.json").read_text())
    assert [(e["task"], e["seed"]) for e in report["episodes"]] == [
        ("reach", 7),
        ("reach", 8),
        ("push", 7),
        ("push", 8),
    ]
    assert [e["success"] for e in report["episodes"]] == [
        *info["per_task"][0]["metrics"]["successes"],
        *info["per_task"][1]["metrics"]["successes"],
    ]
    first = [e for e in logged if e["call"] == 0]
    assert sorted(e["confidence"] for e in report["episodes"]) == sorted(e["confidence"] for e in first)
    assert (out / "confidence.png").stat().st_size > 5_000


def test_push_to_hub_uploads_everything_needed_to_reload(checkpoints, tmp_path):
    from huggingface_hub import HfApi, ModelCard
    from lerobot.configs.default import DatasetConfig
    from lerobot.configs.train import TrainPipelineConfig
    from lerobot.processor import PolicyProcessorPipeline

    path = checkpoints[1]
    policy = GSTVLAPolicy.from_pretrained(path)
    policy.config.repo_id = "user/gstvla-tiny"
    cfg = TrainPipelineConfig(dataset=DatasetConfig(repo_id="local/synthetic_rgbd"), policy=policy.config)
    uploaded: dict[str, list[str]] = {}
    mirror = tmp_path / "hub"

    def fake_upload(self, *, folder_path, repo_id, allow_patterns=None, **kw):
        import fnmatch

        files = [p.relative_to(folder_path).as_posix() for p in Path(folder_path).rglob("*") if p.is_file()]
        if allow_patterns:
            files = [f for f in files if any(fnmatch.fnmatch(f, pat) for pat in allow_patterns)]
        for f in files:  # what the Hub would hold
            (mirror / f).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy(Path(folder_path) / f, mirror / f)
        uploaded.setdefault(repo_id, []).extend(files)
        return SimpleNamespace(repo_url=SimpleNamespace(url=f"https://huggingface.co/{repo_id}"))

    def fake_create(self, repo_id, **kw):
        return SimpleNamespace(repo_id=repo_id, url=f"https://huggingface.co/{repo_id}")

    with (
        patch.object(HfApi, "create_repo", fake_create),
        patch.object(HfApi, "upload_folder", fake_upload),
        patch.object(ModelCard, "validate"),
    ):
        from lerobot.common.train_utils import (
            publish_trained_model,  # what lerobot-train calls with push_to_hub
        )

        pre, post = (
            PolicyProcessorPipeline.from_pretrained(path, config_filename=f"policy_{p}.json")
            for p in ("preprocessor", "postprocessor")
        )
        publish_trained_model(cfg, policy, pre, post, dataset_meta=None)
    files = set(uploaded["user/gstvla-tiny"])
    assert {
        "config.json",
        "model.safetensors",
        "policy_preprocessor.json",
        "policy_postprocessor.json",
        "README.md",
    } <= files
    assert (
        "tokenizer_json" in (mirror / "policy_preprocessor.json").read_text()
    )  # the tokenizer travels in json
    reloaded = GSTVLAPolicy.from_pretrained(mirror)  # everything needed to reload came through
    assert all(
        torch.equal(a, b)
        for a, b in zip(reloaded.state_dict().values(), policy.state_dict().values(), strict=True)
    )
    PolicyProcessorPipeline.from_pretrained(mirror, config_filename="policy_preprocessor.json")
    # Pins GST-VLA's own card (lerobot_gstvla.policy.model_card through LeRobot's card function) with LeRobot's
    # metadata header: the preset's encoder and LM, the stage and steps, the dataset id, the citation.
    card = ModelCard((mirror / "README.md").read_text())
    assert card.data.library_name == "lerobot" and card.data.pipeline_tag == "robotics"
    assert {"robotics", "lerobot", "gstvla"} <= set(card.data.tags)
    assert card.data.datasets == "local/synthetic_rgbd" and card.data.model_name == "gstvla"
    text = card.text
    assert "efficientnet_lite0" in text and "random-weight 2-block LM" in text and "Preset:** tiny" in text
    assert "**Training stage:** stage 1" in text and f"**Steps in this stage:** {cfg.steps}" in text
    assert "`local/synthetic_rgbd`" in text and "lerobot-eval --policy.path=user/gstvla-tiny" in text
    assert "title = {GST-VLA: Structured Gaussian Spatial Tokens for 3D Depth-Aware" in text
    assert "year = {2026}" in text and "Measured results" not in text  # no numbers were given
    assert "a **gstvla** policy trained with" not in text  # not LeRobot's generic body


def test_two_process_ddp_trains_every_stage_with_identical_ranks(dataset, tmp_path, run_cli):
    out = tmp_path / "ddp.json"
    run_cli(
        [
            str(BIN / "torchrun"),
            "--nproc_per_node=2",
            str(REPO / "tests/workers/ddp_stages.py"),
            str(dataset),
            str(out),
        ]
    )
    report = json.loads(out.read_text())
    assert report["world"] == 2
    for stage, r in report["stages"].items():
        assert r["max_abs_diff_between_ranks"] == 0.0, stage
        assert r["trainable"] > 0
    assert report["stages"]["1"]["cot_loss"] == 0.0 and report["stages"]["2"]["cot_loss"] > 0


def test_lerobot_train_under_torchrun_runs_stage_two(dataset, checkpoints, tmp_path, run_cli):
    log = run_cli(
        [
            str(BIN / "torchrun"),
            "--nproc_per_node=2",
            str(BIN / "lerobot-train"),
            f"--config_path={REPO / 'policies_config/tiny_stage2.json'}",
            f"--policy.path={checkpoints[1]}",
            "--policy.stage=2",
            "--dataset.repo_id=local/synthetic_rgbd",
            f"--dataset.root={dataset}",
            *COMMON,
            f"--output_dir={tmp_path / 'ddp_s2'}",
        ]
    )
    assert "Effective batch size: 2 x 2 dp workers" in log
    assert (tmp_path / "ddp_s2/checkpoints/last/pretrained_model/model.safetensors").exists()


def test_lerobot_train_under_accelerate_launch(dataset, tmp_path, run_cli):
    """The README's launcher (``accelerate launch $(which lerobot-train) ...``); this CPU machine runs it as one
    process (``--cpu``): the multi-GPU form needs GPUs, and two-process DDP is covered under torchrun above."""
    log = run_cli(
        [
            str(BIN / "accelerate"),
            "launch",
            "--cpu",
            "--num_processes=1",
            "--num_machines=1",
            "--mixed_precision=no",
            "--dynamo_backend=no",
            str(BIN / "lerobot-train"),
            f"--config_path={REPO / 'policies_config/tiny_stage1.json'}",
            "--dataset.repo_id=local/synthetic_rgbd",
            f"--dataset.root={dataset}",
            *COMMON,
            "--save_freq=1",  # a checkpoint after each of the 2 steps
            f"--output_dir={tmp_path / 'acc_s1'}",
        ]
    )
    assert "Effective batch size: 2 x 1 dp workers" in log
    # Pins that the launched run trained: a finite loss logged at each step, a checkpoint per step, and
    # between them the stage-1 trainable groups (GST, expert) moved while the frozen LM base did not.
    losses = [float(v) for v in re.findall(r"(?<![\w])loss:(\S+)", log)]
    assert len(losses) == 2 and all(math.isfinite(v) for v in losses), log[-3000:]
    ckpts = tmp_path / "acc_s1/checkpoints"
    first, second = (
        load_file(ckpts / step / "pretrained_model/model.safetensors") for step in ("000001", "000002")
    )
    assert (ckpts / "last/pretrained_model/model.safetensors").exists()
    roles = {
        name: role
        for name, (role, _) in GSTVLAPolicy.from_pretrained(ckpts / "000002/pretrained_model")
        .parameter_roles()
        .items()
    }
    moved = {roles[k] for k in first if k in roles and not torch.equal(first[k], second[k])}
    assert {"gst", "expert"} <= moved and "lm_base" not in moved, moved
