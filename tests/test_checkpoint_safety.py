"""A checkpoint's processor files can only name registered steps of LeRobot or GST-VLA: an import path
(LeRobot issue #4219: a step naming subprocess.Popen runs its command) is refused before anything is
constructed, through LeRobot's own factory as lerobot-eval calls it."""

from __future__ import annotations

import json

import pytest
import torch
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.policies.factory import make_pre_post_processors
from synthetic_data import make_dataset, save_untrained_checkpoint

import lerobot_policy_gstvla  # noqa: F401
from lerobot_gstvla.policy.configuration_gstvla import GSTVLAConfig


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    root = tmp_path_factory.mktemp("ds") / "synthetic"
    make_dataset(root, episodes=1, frames=4)
    ds = LeRobotDataset("local/synthetic_rgbd", root=root, depth_output_unit="m")
    cfg = GSTVLAConfig.tiny(device="cpu", push_to_hub=False)
    out = save_untrained_checkpoint(cfg, ds, tmp_path_factory.mktemp("ckpt"))
    return cfg, out


def test_a_clean_checkpoint_loads_its_processors(checkpoint):
    cfg, path = checkpoint
    pre, post = make_pre_post_processors(cfg, pretrained_path=str(path))
    names = [type(s).__name__ for s in pre.steps]
    assert "GSTVLACameraProcessorStep" in names and "GSTVLAObservationCheckStep" in names
    assert pre.steps[names.index("GSTVLACameraProcessorStep")].reference_median_m == pytest.approx(
        0.8, abs=0.1
    )


@pytest.mark.parametrize("trust", [False, True])
def test_an_import_path_step_is_refused_before_it_runs(checkpoint, tmp_path, trust):
    cfg, path = checkpoint
    bad = tmp_path / "bad"
    bad.mkdir()
    for f in path.iterdir():
        (bad / f.name).write_bytes(f.read_bytes())
    marker = tmp_path / "pwned"
    spec = json.loads((bad / "policy_preprocessor.json").read_text())
    spec["steps"].insert(0, {"class": "subprocess.Popen", "config": {"args": ["touch", str(marker)]}})
    (bad / "policy_preprocessor.json").write_text(json.dumps(spec))
    refused = r"policy_preprocessor.json: step 0 names no registered step .*subprocess.Popen"
    with pytest.raises(ValueError, match=refused):
        make_pre_post_processors(cfg, pretrained_path=str(bad), trust_remote_code=trust)
    assert not marker.exists()


def test_the_text_step_reads_the_reasoning_config_and_old_text_fields_are_named(checkpoint, tmp_path):
    cfg, path = checkpoint
    spec = json.loads((path / "policy_preprocessor.json").read_text())
    (text,) = [s for s in spec["steps"] if s.get("registry_name") == "gstvla_text_processor"]
    assert set(text["config"]) == {"tokenizer_json", "pad_token", "eos_token", "reasoning"}
    assert text["config"]["reasoning"]["max_cot_tokens"] == cfg.reasoning.max_cot_tokens == 96
    assert text["config"]["reasoning"]["thoughts"] == ["c1", "c2", "c3", "c4"]
    old = tmp_path / "old"
    old.mkdir()
    for f in path.iterdir():
        (old / f.name).write_bytes(f.read_bytes())
    saved = text["config"].pop("reasoning")  # the layout of checkpoints saved before 2026-12-16
    text["config"] |= {
        k: saved[k]
        for k in ("max_instruction_tokens", "max_cot_tokens", "thoughts", "cot_decimals", "use_cot")
    }
    (old / "policy_preprocessor.json").write_text(json.dumps(spec))
    with pytest.raises(
        ValueError, match=r"policy_preprocessor.json: step \d+ 'gstvla_text_processor' holds \['cot_decimals'"
    ):
        make_pre_post_processors(cfg, pretrained_path=str(old))


def test_an_unknown_step_name_and_a_broken_file_name_the_file(checkpoint, tmp_path):
    cfg, path = checkpoint
    bad = tmp_path / "bad"
    bad.mkdir()
    for f in path.iterdir():
        (bad / f.name).write_bytes(f.read_bytes())
    spec = json.loads((bad / "policy_postprocessor.json").read_text())
    spec["steps"][0]["registry_name"] = "not_a_step"
    (bad / "policy_postprocessor.json").write_text(json.dumps(spec))
    with pytest.raises(
        ValueError, match="policy_postprocessor.json: step 0 'not_a_step' is not a registered"
    ):
        make_pre_post_processors(cfg, pretrained_path=str(bad))
    (bad / "policy_preprocessor.json").write_text('{"steps": [')
    with pytest.raises(ValueError, match="policy_preprocessor.json: not a readable processor pipeline file"):
        make_pre_post_processors(cfg, pretrained_path=str(bad))


def _copy(path, to):
    to.mkdir()
    for f in path.iterdir():
        (to / f.name).write_bytes(f.read_bytes())
    return to


def test_the_architecture_is_recorded_and_a_different_one_is_refused(checkpoint, tmp_path):
    from dataclasses import replace

    from lerobot_gstvla.policy.configuration_gstvla import ARCHITECTURE_FILE
    from lerobot_gstvla.policy.modeling_gstvla import GSTVLAPolicy

    cfg, path = checkpoint
    recorded = json.loads((path / ARCHITECTURE_FILE).read_text())
    assert recorded["expert.num_heads"] == 4 and recorded["gst.token_type"] == "gaussian"
    assert "loss" not in recorded and "reasoning.max_cot_tokens" not in recorded
    loaded = GSTVLAPolicy.from_pretrained(path)  # the same architecture loads
    assert loaded.config.expert.num_heads == 4
    other = GSTVLAPolicy.config_class.from_pretrained(path)
    other.expert = replace(other.expert, num_heads=8)  # same tensor shapes, another function
    with pytest.raises(ValueError, match=r"expert.num_heads: checkpoint 4, config 8"):
        GSTVLAPolicy.from_pretrained(path, config=other)
    runtime = GSTVLAPolicy.config_class.from_pretrained(path)
    runtime.reasoning = replace(runtime.reasoning, max_cot_tokens=40)  # a run-time knob is not architecture
    assert GSTVLAPolicy.from_pretrained(path, config=runtime).config.reasoning.max_cot_tokens == 40


def test_nan_weights_and_a_truncated_file_name_the_file(checkpoint, tmp_path):
    from safetensors.torch import load_file, save_file

    from lerobot_gstvla.policy.modeling_gstvla import GSTVLAPolicy

    _, path = checkpoint
    nan = _copy(path, tmp_path / "nan")
    state = load_file(nan / "model.safetensors")
    name = next(k for k in state if k.startswith("model.expert."))
    state[name] = torch.full_like(state[name], float("nan"))
    save_file(state, nan / "model.safetensors")
    with pytest.raises(RuntimeError, match=rf"model.safetensors: non-finite values in \['{name}'\]"):
        GSTVLAPolicy.from_pretrained(nan)
    cut = _copy(path, tmp_path / "cut")
    data = (cut / "model.safetensors").read_bytes()
    (cut / "model.safetensors").write_bytes(data[: len(data) // 2])
    with pytest.raises(RuntimeError, match=r"model.safetensors cannot be read .*truncated"):
        GSTVLAPolicy.from_pretrained(cut)


def test_normaliser_statistics_of_another_shape_fail_at_load(checkpoint, tmp_path):
    from safetensors.torch import load_file, save_file

    cfg, path = checkpoint
    bad = _copy(path, tmp_path / "stats")
    stats_file = next(bad.glob("policy_preprocessor_step_*_normalizer_processor.safetensors"))
    stats = load_file(stats_file)
    key = "observation.state.mean"
    stats[key] = stats[key][:3]
    save_file(stats, stats_file)
    wrong = rf"{stats_file.name}: observation.state .* shape \(3,\), the policy's is \(8,\)"
    with pytest.raises(ValueError, match=wrong):
        make_pre_post_processors(cfg, pretrained_path=str(bad))


def test_a_broken_config_json_names_the_file(checkpoint, tmp_path):
    from lerobot_gstvla.policy.modeling_gstvla import GSTVLAPolicy

    _, path = checkpoint
    bad = _copy(path, tmp_path / "cfg")
    text = (bad / "config.json").read_text()
    (bad / "config.json").write_text(text[: len(text) // 3])
    with pytest.raises(
        ValueError, match=r"cfg/config.json cannot be read as a GST-VLA config \(JSONDecodeError"
    ):
        GSTVLAPolicy.from_pretrained(bad)
    spec = json.loads(text)
    spec["expert"]["num_heads"] = "four"
    (bad / "config.json").write_text(json.dumps(spec))
    with pytest.raises(ValueError, match=r"cfg/config.json cannot be read as a GST-VLA config"):
        GSTVLAPolicy.from_pretrained(bad)


def test_a_hub_id_that_cannot_be_downloaded_names_the_file(checkpoint, monkeypatch):
    from lerobot_gstvla.policy.processor_gstvla import make_gstvla_pre_post_processors_from_pretrained

    cfg, _ = checkpoint
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    with pytest.raises(
        FileNotFoundError, match="policy_preprocessor.json of someone/not-cached: not a local file"
    ):
        make_gstvla_pre_post_processors_from_pretrained(cfg, "someone/not-cached")


def test_a_hub_checkpoint_in_the_local_cache_is_checked_and_loads(checkpoint, tmp_path, monkeypatch):
    """The Hub branch: files come from hf_hub_download (here served from a local folder standing in for
    the Hub's cache), are checked, then loaded."""
    import lerobot_gstvla.policy.processor_gstvla as proc

    cfg, path = checkpoint
    asked = []

    def fake_download(repo_id, filename, revision=None, **kw):
        asked.append((repo_id, filename))
        return str(path / filename)

    import lerobot.processor.pipeline as pipeline

    monkeypatch.setattr("huggingface_hub.hf_hub_download", fake_download)
    monkeypatch.setattr(pipeline, "hf_hub_download", fake_download)
    pre, post = proc.make_gstvla_pre_post_processors_from_pretrained(cfg, "someone/tiny-gstvla")
    assert asked[:2] == [
        ("someone/tiny-gstvla", "policy_preprocessor.json"),
        ("someone/tiny-gstvla", "policy_postprocessor.json"),
    ]  # checked before LeRobot loads
    assert any(type(s).__name__ == "GSTVLACameraProcessorStep" for s in pre.steps) and post.steps
