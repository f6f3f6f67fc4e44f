"""GSTVLAPolicy and its processors on a small RGB-D LeRobotDataset (tiny preset, in process)."""

from __future__ import annotations

import copy
from dataclasses import replace

import numpy as np
import pytest
import torch
from lerobot.policies.factory import (
    get_policy_class,
    make_policy,
    make_policy_config,
    make_pre_post_processors,
)
from lerobot.processor import PolicyProcessorPipeline
from lerobot.utils.constants import OBS_LANGUAGE_TOKENS, OBS_STATE
from synthetic_data import ACTION_DIM, SIZE, STATE_DIM, K

import lerobot_policy_gstvla  # noqa: F401  (registers the plugin as LeRobot would)
from lerobot_gstvla.keys import OBS_DACOT_TOKENS
from lerobot_gstvla.model.gstvla import STAGE_ROLES
from lerobot_gstvla.policy.configuration_gstvla import GSTVLAConfig
from lerobot_gstvla.policy.modeling_gstvla import GSTVLAPolicy
from lerobot_gstvla.policy.processor_gstvla import GSTVLACameraProcessorStep

CHUNK = 10


@pytest.fixture(scope="module")
def dataset(synthetic_train):
    return synthetic_train


def tiny(**kw) -> GSTVLAConfig:
    return GSTVLAConfig.tiny(device="cpu", push_to_hub=False, **kw)


@pytest.fixture(scope="module")
def built(dataset):
    torch.manual_seed(0)
    cfg = tiny(stage=2)
    policy = make_policy(cfg, ds_meta=dataset.meta)
    pre, post = make_pre_post_processors(cfg, dataset_stats=dataset.meta.stats)
    return policy, pre, post


def raw_batch(dataset, n=4):
    return next(iter(torch.utils.data.DataLoader(dataset, batch_size=n, shuffle=False)))


def test_classes_resolve_by_lerobot_convention():
    assert get_policy_class("gstvla") is GSTVLAPolicy
    cfg = make_policy_config("gstvla")
    assert isinstance(cfg, GSTVLAConfig) and cfg.type == "gstvla" and GSTVLAPolicy.name == "gstvla"
    assert (
        cfg.gst.num_queries == 128 and cfg.reasoning.lora_r == 16 and cfg.loss.cot_weight == 0.5
    )  # paper numbers


def test_plugin_is_discovered_by_its_distribution_name():
    """Pins LeRobot's own discovery: in a clean interpreter that never imports the plugin, LeRobot's
    ``register_third_party_plugins`` (run by every lerobot-* command) finds the installed distribution by
    its ``lerobot_policy_`` name, and importing it registers ``gstvla`` as a policy type, the processor
    steps, the ``gstvla_fetch`` / ``gstvla_libero`` env types and the gymnasium ids. Importing
    ``lerobot_gstvla`` (what ``lerobot_gstvla.model`` runs first) registers none of them."""
    import importlib.metadata
    import json

    from paths import fresh_interpreter

    assert (
        importlib.metadata.distribution("lerobot_policy_gstvla").metadata["Name"] == "lerobot_policy_gstvla"
    )
    probe = (
        "import json, sys\n"
        "import gymnasium as gym\n"
        "from lerobot.configs.policies import PreTrainedConfig\n"
        "from lerobot.envs.configs import EnvConfig\n"
        "from lerobot.processor import ProcessorStepRegistry\n"
        "def known():\n"
        "    return {'policy': 'gstvla' in PreTrainedConfig.get_known_choices(),\n"
        "            'envs': sorted(set(EnvConfig.get_known_choices()) & {'gstvla_fetch', 'gstvla_libero'}),\n"
        "            'steps': sorted(s for s in ProcessorStepRegistry.list() if s.startswith('gstvla_')),\n"
        "            'gym': 'gstvla_fetch/pick_place' in gym.registry}\n"
        "before = known()\n"
        "import lerobot_gstvla\n"
        "package = known()\n"
        "from lerobot.utils.import_utils import register_third_party_plugins\n"
        "register_third_party_plugins()\n"
        "print(json.dumps([before, package, known(), 'lerobot_policy_gstvla' in sys.modules]))\n"
    )
    before, package, after, imported = json.loads(fresh_interpreter(probe))
    nothing = {"policy": False, "envs": [], "steps": [], "gym": False}
    assert before == package == nothing, (before, package)
    assert after == {
        "policy": True,
        "envs": ["gstvla_fetch", "gstvla_libero"],
        "steps": [  # the policy's three, and the envs' RGB-D feature step
            "gstvla_camera_processor",
            "gstvla_observation_check",
            "gstvla_rgbd_features",
            "gstvla_text_processor",
        ],
        "gym": True,
    }
    assert imported


def test_forward_gives_the_same_float_keys_every_step_and_does_not_mutate_the_batch(built, dataset):
    policy, pre, _ = built
    b = pre(raw_batch(dataset))
    before = {k: v.clone() for k, v in b.items() if isinstance(v, torch.Tensor)}
    keys = None
    for _ in range(2):
        loss, out = policy.forward(b)
        assert torch.isfinite(loss) and all(isinstance(v, float) for v in out.values())
        keys = keys or set(out)
        assert set(out) == keys == {"loss", "flow_loss", "cot_loss", "depth_loss", "load_balance"}
    assert out["cot_loss"] > 0  # stage 2 trains the DA-CoT
    assert all(torch.equal(before[k], b[k]) for k in before)


def test_values_reaching_the_model_equal_the_dataset_values(built, dataset):
    _, pre, _ = built
    raw = raw_batch(dataset)
    b = pre(raw)
    # K: exactly the stored intrinsics, rescaled for the 64 -> 128 px resize; never normalised
    scale = torch.tensor([2.0, 2.0, 1.0])[:, None]
    assert torch.allclose(b["observation.intrinsics.front"], torch.as_tensor(K) * scale)
    # depth: metric metres, nearest-resized, invalid band kept at 0
    assert torch.equal(
        b["observation.images.front_depth"][:, :, ::2, ::2], raw["observation.images.front_depth"]
    )
    assert b["observation.images.front_depth"][:, :, :4].abs().max() == 0
    # DA-CoT vectors untouched; their text is tokenised
    assert torch.equal(b["observation.dacot"], raw["observation.dacot"]) and OBS_DACOT_TOKENS in b
    # only the state is normalised (mean/std of the dataset)
    stats = dataset.meta.stats[OBS_STATE]
    expected = (raw[OBS_STATE] - torch.as_tensor(stats["mean"])) / (torch.as_tensor(stats["std"]) + 1e-8)
    assert torch.allclose(b[OBS_STATE], expected.float(), atol=1e-5)


def test_stage_freezing_follows_the_design_table(built):
    policy, _, _ = built
    names = [n for n, _ in policy.named_parameters()]
    for stage in (1, 2, 3):
        policy.config.stage = stage
        policy.apply_stage()
        roles = policy.parameter_roles()
        random_lm = stage == 2 and policy.config.lm_base_trains_in_stage2  # the tiny preset's LM is random
        assert random_lm == (stage == 2)
        expected = STAGE_ROLES[stage] | ({"lm_base"} if random_lm else set())
        for name, (role, p) in roles.items():
            assert p.requires_grad == (role in expected), (stage, name, role)
        assert [n for n, _ in policy.named_parameters()] == names  # identical names in every stage
        groups = policy.get_optim_params()
        in_groups = [p for g in groups for p in g["params"]]
        assert all(p.requires_grad for p in in_groups)
        assert len(in_groups) == sum(p.requires_grad for p in policy.parameters())
        assert {g["name"] for g in groups} == {
            1: {"heads", "expert"},
            2: {"lora", "heads", "expert", "lm_base"},
            3: {"lora", "heads", "expert", "lm_base"},
        }[stage]
        assert all(g["lr"] == policy.config.stage_lr for g in groups)
    assert not any(p.requires_grad for role, p in roles.values() if role == "encoder")
    policy.config.stage = 2
    policy.apply_stage()


def test_frozen_parts_get_no_gradient_and_stay_in_eval_mode(built, dataset):
    policy, pre, _ = built
    policy.train()
    assert not policy.model.semantic_encoder.training and policy.model.gst.training
    policy.zero_grad()
    loss, _ = policy.forward(pre(raw_batch(dataset)))
    loss.backward()
    for role, p in policy.parameter_roles().values():
        if not p.requires_grad:
            assert p.grad is None, role
    lora = [p for role, p in policy.parameter_roles().values() if role == "lm_lora"]
    assert any(p.grad.abs().sum() > 0 for p in lora)  # stage 2 trains the adapters


def test_select_action_runs_inference_once_per_chunk_and_reset_clears_the_queue(built, dataset):
    policy, pre, post = built
    policy.eval()
    calls = []
    original = policy.model.sample_actions
    policy.model.sample_actions = lambda *a, **k: calls.append(1) or original(*a, **k)
    try:
        b = pre(raw_batch(dataset, n=2))
        policy.reset()
        actions = [policy.select_action(b) for _ in range(7)]
        assert len(calls) == 2  # n_action_steps = 5: a new chunk at steps 0 and 5
        assert actions[0].shape == (2, ACTION_DIM) and post(actions[0]).shape == (2, ACTION_DIM)
        policy.reset()
        policy.select_action(b)
        assert len(calls) == 3
    finally:
        policy.model.sample_actions = original
    assert len(policy.last_cot) == 2


def test_cot_confidence_is_computed_only_when_read_or_logged(built, dataset, tmp_path, monkeypatch):
    import json
    import math

    import lerobot_gstvla.policy.modeling_gstvla as modeling
    from lerobot_gstvla.dacot.confidence import depth_agreement
    from lerobot_gstvla.dacot.schema import DaCoT, render

    policy, pre, _ = built
    policy.eval()
    b = pre(raw_batch(dataset, n=2))
    depth = b["observation.images.front_depth"][:, 0].numpy()  # (2, H, W) metres
    Kb = b["observation.intrinsics.front"].double().numpy()
    # row 0: a chain whose c1 lies on the observed surface at pixel (u, v); row 1: no c1
    u, v = 70, 60
    z = float(depth[0, v, u])
    c1 = ((u + 0.5 - Kb[0, 0, 2]) * z / Kb[0, 0, 0], (v + 0.5 - Kb[0, 1, 2]) * z / Kb[0, 1, 1], z)
    chains = [render(DaCoT(centroid=c1), decimals=4), "no thought here"]
    original = policy.model.sample_actions

    def sample_actions(*a, **k):  # the model's real output, with chains a trained policy could generate
        out = original(*a, **k)
        out.reasoning.cot_text = list(chains)
        return out

    scored = []
    monkeypatch.setattr(policy.model, "sample_actions", sample_actions)
    monkeypatch.setattr(modeling, "depth_agreement", lambda *a: scored.append(a) or depth_agreement(*a))
    policy.predict_action_chunk(b)
    assert scored == [] and policy._last_parsed is None  # nothing asked for them
    conf = policy.last_cot_confidence
    assert len(scored) == 2  # one score per row, on the first read
    window = depth[0, v - 2 : v + 3, u - 2 : u + 3]
    residual = abs(float(policy.last_cot_parsed[0].record.centroid[2]) - float(np.median(window)))
    assert conf[0] == pytest.approx(math.exp(-residual / 0.05)) and conf[0] > 0.9 and conf[1] == 0.0
    assert policy.last_cot_confidence == conf and len(scored) == 2  # once per inference
    # with cot_log set, every inference scores its chains for the log
    log = tmp_path / "cot.jsonl"
    monkeypatch.setattr(policy.config, "cot_log", str(log))
    policy.predict_action_chunk(b)
    assert len(scored) == 4
    rows = [json.loads(line) for line in log.read_text().splitlines()]
    assert [r["row"] for r in rows] == [0, 1] and [r["text"] for r in rows] == chains
    assert [r["confidence"] for r in rows] == policy.last_cot_confidence == conf
    assert rows[1]["residual_m"] is None and len(scored) == 4


def test_temporal_ensembling_queries_every_step(built, dataset):
    policy, pre, _ = built
    cfg = copy.deepcopy(policy.config)
    cfg.n_action_steps = 1
    cfg.expert.temporal_ensemble_coeff = 0.01
    te = copy.copy(policy)
    te.config = cfg
    te.reset()
    b = pre(raw_batch(dataset, n=1))
    first = te.predict_action_chunk(b, noise=torch.zeros(1, CHUNK, ACTION_DIM))
    assert torch.equal(te.select_action(b, noise=torch.zeros(1, CHUNK, ACTION_DIM)), first[:, 0])
    second = te.select_action(b, noise=torch.zeros(1, CHUNK, ACTION_DIM))
    # step 2 averages chunk 1's second action and chunk 2's first, weights exp(-0.01 i)
    w = torch.tensor([1.0, float(np.exp(-0.01))])
    assert torch.allclose(second, (w[0] * first[:, 1] + w[1] * first[:, 0]) / w.sum(), atol=1e-6)
    with pytest.raises(ValueError, match="n_action_steps=1"):
        tiny(n_action_steps=5, expert=replace(cfg.expert, temporal_ensemble_coeff=0.01))


def test_a_different_instruction_gives_different_actions(built, dataset):
    policy, pre, _ = built
    policy.eval()
    raw = raw_batch(dataset, n=1)
    noise = torch.zeros(1, CHUNK, ACTION_DIM)
    a = policy.predict_action_chunk(pre(raw), noise=noise)
    raw2 = dict(
        raw,
        task=["push the blue block to the left"]
        if raw["task"][0] != "push the blue block to the left"
        else ["pick up the red cube"],
    )
    b = policy.predict_action_chunk(pre(raw2), noise=noise)
    assert not torch.allclose(a, b)


def test_save_and_load_round_trip_is_bit_identical(built, dataset, tmp_path):
    policy, pre, post = built
    policy.save_pretrained(tmp_path)
    pre.save_pretrained(tmp_path)
    post.save_pretrained(tmp_path)
    from safetensors.torch import load_file

    stored = load_file(tmp_path / "model.safetensors")
    assert stored and not any(
        k.startswith("model.semantic_encoder.") for k in stored
    )  # rebuilt from the wheel
    loaded = GSTVLAPolicy.from_pretrained(tmp_path)
    sd, sd2 = policy.state_dict(), loaded.state_dict()
    assert sd.keys() == sd2.keys() and all(torch.equal(sd[k], sd2[k]) for k in sd)
    pre2 = PolicyProcessorPipeline.from_pretrained(tmp_path, config_filename="policy_preprocessor.json")
    raw = raw_batch(dataset, n=2)
    b, b2 = pre(raw), pre2(raw)
    assert torch.equal(b[OBS_LANGUAGE_TOKENS], b2[OBS_LANGUAGE_TOKENS])
    assert torch.equal(b[OBS_STATE], b2[OBS_STATE])
    noise = torch.randn(2, CHUNK, ACTION_DIM, generator=torch.Generator().manual_seed(0))
    policy.eval()
    assert torch.equal(
        policy.predict_action_chunk(b, noise=noise), loaded.predict_action_chunk(b2, noise=noise)
    )


def test_constant_intrinsics_from_the_config_and_a_clear_error_without_any(dataset):
    step = GSTVLACameraProcessorStep(camera="front", image_size=SIZE, intrinsics=K.tolist())
    obs = {
        "observation.images.front": torch.rand(1, 3, SIZE, SIZE),
        "observation.images.front_depth": torch.ones(1, 1, SIZE, SIZE),
    }
    out = step.observation(dict(obs))
    assert torch.equal(out["observation.intrinsics.front"][0], torch.as_tensor(K))
    with pytest.raises(KeyError, match="observation.intrinsics.front"):
        GSTVLACameraProcessorStep(camera="front", image_size=SIZE).observation(dict(obs))
    cfg = tiny()
    cfg.input_features = {k: v for k, v in _features(dataset).items() if k != "observation.intrinsics.front"}
    with pytest.raises(ValueError, match="no intrinsics for camera 'front'"):
        cfg.validate_features()


def _features(dataset):
    from lerobot.utils.feature_utils import dataset_to_policy_features

    return {k: v for k, v in dataset_to_policy_features(dataset.meta.features).items() if k != "action"}


def test_boundary_errors_name_the_key():
    step = GSTVLACameraProcessorStep(camera="front", image_size=SIZE, intrinsics=K.tolist())
    img = torch.rand(1, 3, SIZE, SIZE)
    with pytest.raises(ValueError, match="observation.images.front_depth is"):
        step.observation(
            {"observation.images.front": img, "observation.images.front_depth": torch.ones(1, 1, 32, 32)}
        )
    with pytest.raises(KeyError, match="observation.images.front_depth missing"):
        step.observation({"observation.images.front": img})
    mm_depth = {
        "observation.images.front": img,
        "observation.images.front_depth": torch.full((1, 1, SIZE, SIZE), 800.0),
    }
    out = step.observation(dict(mm_depth))  # "auto": 800 is no scene in metres, 0.8 m in millimetres
    assert torch.allclose(out["observation.images.front_depth"], torch.full((1, 1, SIZE, SIZE), 0.8))
    assert step.trained_depth_unit == "mm" and step.reference_median_m == pytest.approx(0.8)
    declared_m = GSTVLACameraProcessorStep(
        camera="front", image_size=SIZE, intrinsics=K.tolist(), depth_unit="m"
    )
    with pytest.raises(
        ValueError, match="implausible in the declared unit --policy.depth_unit=m .they are mm"
    ):
        declared_m.observation(dict(mm_depth))  # millimetres declared as metres
    declared_mm = GSTVLACameraProcessorStep(
        camera="front", image_size=SIZE, intrinsics=K.tolist(), depth_unit="mm"
    )
    metres = {
        "observation.images.front": img,
        "observation.images.front_depth": torch.full((1, 1, SIZE, SIZE), 0.8),
    }
    with pytest.raises(ValueError, match="declared unit --policy.depth_unit=mm .they are m:"):
        declared_mm.observation(dict(metres))  # metres declared as millimetres
    out = declared_mm.observation(dict(mm_depth))
    assert torch.allclose(out["observation.images.front_depth"], torch.full((1, 1, SIZE, SIZE), 0.8))


def test_non_finite_depth_is_masked_not_propagated():
    step = GSTVLACameraProcessorStep(camera="front", image_size=SIZE, intrinsics=K.tolist())
    depth = torch.ones(1, 1, SIZE, SIZE)
    depth[0, 0, 0, :3] = torch.tensor([float("nan"), float("inf"), -1.0])
    out = step.observation(
        {"observation.images.front": torch.rand(1, 3, SIZE, SIZE), "observation.images.front_depth": depth}
    )
    d = out["observation.images.front_depth"]
    assert torch.isfinite(d).all() and d[0, 0, 0, :3].tolist() == [0.0, 0.0, 0.0] and d[0, 0, 1, 0] == 1.0


def test_missing_instruction_and_missing_dacot_are_clear_errors(built, dataset):
    policy, pre, _ = built
    raw = raw_batch(dataset, n=1)
    with pytest.raises(KeyError, match="'task'"):
        pre({k: v for k, v in raw.items() if k != "task"})
    b = pre({k: v for k, v in raw.items() if not k.startswith("observation.dacot")})
    with pytest.raises(KeyError, match="gstvla-annotate"):
        policy.forward(b)
    assert b[OBS_STATE].shape[-1] == STATE_DIM


@pytest.mark.parametrize(
    ("stage", "use_cot", "cot_weight", "trains"),
    [
        (1, True, 0.5, False),
        (2, True, 0.5, True),
        (3, True, 0.5, True),
        (2, False, 0.5, False),
        (3, True, 0.0, False),
    ],
)
def test_trains_cot_decides_both_the_dataset_check_and_the_cot_targets(
    built, dataset, stage, use_cot, cot_weight, trains
):
    policy, pre, _ = built
    cfg = copy.deepcopy(policy.config)  # with the dataset's features
    cfg.stage = stage
    cfg.reasoning = replace(cfg.reasoning, use_cot=use_cot)
    cfg.loss = replace(cfg.loss, cot_weight=cot_weight)
    assert cfg.trains_cot is trains
    features = {k: v for k, v in dataset.meta.features.items() if not k.startswith("observation.dacot")}
    if trains:  # training on a dataset without the DA-CoT annotations is refused at setup
        with pytest.raises(ValueError, match="trains the DA-CoT"):
            cfg.set_dataset_feature_metadata(features)
    else:
        cfg.set_dataset_feature_metadata(features)
    saved = policy.config  # the same rule picks the CoT targets out of a training batch
    try:
        policy.config = cfg
        x = policy._inputs(pre(raw_batch(dataset, n=2)), training=True)
    finally:
        policy.config = saved
    assert (x.cot_ids is not None) is trains and (x.cot_mask is not None) is trains


def test_a_checkpoint_that_does_not_match_the_config_is_an_error(built, tmp_path):
    from safetensors.torch import load_file, save_file

    policy, _, _ = built
    policy.save_pretrained(tmp_path)
    state = load_file(tmp_path / "model.safetensors")
    del state[next(k for k in state if k.startswith("model.gst."))]
    save_file(state, tmp_path / "model.safetensors")
    with pytest.raises(RuntimeError, match="missing"):
        GSTVLAPolicy.from_pretrained(tmp_path)


def test_depth_resize_is_centred_on_pixels_like_the_rescaled_K():
    """A tilted plane rendered at 480 x 640 through K, resized to 224: each resized depth pixel must be
    the plane's depth along the ray of its own centre through the rescaled K, within half a source pixel."""
    H, W = 480, 640
    K = torch.tensor([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])
    n, d = torch.tensor([0.3, -0.2, 1.0]), 1.2  # plane n . X = d

    def plane_depth(K, h, w):
        v, u = torch.meshgrid(torch.arange(h) + 0.5, torch.arange(w) + 0.5, indexing="ij")
        rays = torch.stack([u, v, torch.ones_like(u)], -1) @ torch.linalg.inv(K).T  # z = 1
        return d / (rays @ n)  # z of the hit point

    step = GSTVLACameraProcessorStep(camera="front", image_size=224)
    obs = step.observation(
        {
            "observation.images.front": torch.zeros(1, 3, H, W),
            "observation.images.front_depth": plane_depth(K, H, W)[None, None],
            "observation.intrinsics.front": K[None],
        }
    )
    expected = plane_depth(obs["observation.intrinsics.front"][0], 224, 224)
    got = obs["observation.images.front_depth"][0, 0]
    # half a source pixel of the plane's depth gradient bounds the error of the centred rule
    du = (plane_depth(K, H, W)[:, 1:] - plane_depth(K, H, W)[:, :-1]).abs().max()
    dv = (plane_depth(K, H, W)[1:] - plane_depth(K, H, W)[:-1]).abs().max()
    assert (got - expected).abs().max() <= 0.5 * (du + dv) + 1e-5
    # the floor rule (plain nearest) is off by more than that: shifted towards the top-left
    floor = torch.nn.functional.interpolate(
        plane_depth(K, H, W)[None, None], size=(224, 224), mode="nearest"
    )[0, 0]
    assert (floor - expected).abs().max() > 0.5 * (du + dv) + 1e-5
