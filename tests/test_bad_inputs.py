"""Bad inputs at the policy boundary, fed through LeRobot's own factories on the tiny preset: each is a
clear error that names the key (and the fix), or has one obvious meaning and is handled. No case may
pass silently, give NaN, or fail with a traceback that names neither key nor fix.

The table in docs/reliability.md counts these cases.
"""

from __future__ import annotations

import copy
from dataclasses import replace

import pytest
import torch
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.policies.factory import make_policy, make_pre_post_processors
from lerobot.utils.constants import ACTION, OBS_STATE
from synthetic_data import SIZE, K, make_dataset, synthetic_dataset

import lerobot_policy_gstvla  # noqa: F401
from lerobot_gstvla.policy.configuration_gstvla import GSTVLAConfig

IMG, DEPTH, KEY_K = (
    "observation.images.front",
    "observation.images.front_depth",
    "observation.intrinsics.front",
)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return synthetic_dataset(tmp_path_factory.mktemp("ds") / "synthetic", episodes=2, frames=6)


@pytest.fixture(scope="module")
def built(dataset):
    torch.manual_seed(0)
    cfg = GSTVLAConfig.tiny(device="cpu", push_to_hub=False, stage=2)
    policy = make_policy(cfg, ds_meta=dataset.meta)
    pre, post = make_pre_post_processors(cfg, dataset_stats=dataset.meta.stats)
    pre(
        next(iter(torch.utils.data.DataLoader(dataset, batch_size=2)))
    )  # as training does: the reference depth
    return cfg, policy, pre


@pytest.fixture()
def raw(dataset):
    return next(iter(torch.utils.data.DataLoader(dataset, batch_size=2, shuffle=False)))


def set_(key, fn):
    def edit(b):
        b[key] = fn(b[key].clone())
        return b

    return edit


def _nan_pixel(x):
    x[0, 0, 5, 5] = float("nan")
    return x


def _nan_state(x):
    x[1, 2] = float("nan")
    return x


def _one_valid(x):
    x.zero_()
    x[0, 0, 10, 10] = 1.0
    return x


def _K(fn):
    def edit(k):
        fn(k)
        return k

    return edit


# (case, edit of the raw batch, exception, text the message must contain)
ERRORS = [
    ("depth all zero", set_(DEPTH, torch.zeros_like), ValueError, "valid depth pixels"),
    (
        "depth all NaN",
        set_(DEPTH, lambda d: torch.full_like(d, float("nan"))),
        ValueError,
        "valid depth pixels",
    ),
    (
        "depth all inf",
        set_(DEPTH, lambda d: torch.full_like(d, float("inf"))),
        ValueError,
        "valid depth pixels",
    ),
    ("depth one valid pixel", set_(DEPTH, _one_valid), ValueError, "carries no geometry"),
    ("depth x10", set_(DEPTH, lambda d: d * 10), ValueError, "of the data this policy was trained on"),
    ("depth x0.1", set_(DEPTH, lambda d: d * 0.1), ValueError, "of the data this policy was trained on"),
    (
        "float millimetres stored as metres (LeRobot multiplies by 1000 on read)",
        set_(DEPTH, lambda d: d * 1e6),
        ValueError,
        "1000 x too far for millimetres",
    ),
    (
        "depth normalised to 0-1 (16-bit PNG / 65535)",
        set_(DEPTH, lambda d: d * 1000 / 65535),
        ValueError,
        "is implausible",
    ),
    ("K NaN", set_(KEY_K, _K(lambda k: k[:, 0, 0].fill_(float("nan")))), ValueError, "non-finite"),
    ("K singular (fx = 0)", set_(KEY_K, _K(lambda k: k[:, 0, 0].fill_(0.0))), ValueError, "focal lengths"),
    ("K negative focal", set_(KEY_K, _K(lambda k: k[:, 1, 1].mul_(-1))), ValueError, "focal lengths"),
    ("K transposed", set_(KEY_K, lambda k: k.transpose(1, 2).contiguous()), ValueError, "transposed"),
    (
        "K principal point outside",
        set_(KEY_K, _K(lambda k: k[:, 0, 2].fill_(10 * SIZE))),
        ValueError,
        "outside",
    ),
    ("K wrong shape", set_(KEY_K, lambda k: k[:, :2]), ValueError, KEY_K),
    ("RGB 0-255 floats", set_(IMG, lambda x: x * 255), ValueError, "divide 0-255"),
    (
        "RGB channels last",
        set_(IMG, lambda x: x.permute(0, 2, 3, 1).contiguous()),
        ValueError,
        "channels-last",
    ),
    ("RGB one NaN pixel", set_(IMG, _nan_pixel), ValueError, "non-finite pixel"),
    ("RGB int32", set_(IMG, lambda x: (x * 255).to(torch.int32)), TypeError, IMG),
    ("state NaN", set_(OBS_STATE, _nan_state), ValueError, "non-finite values in rows [1]"),
    (
        "state wrong width",
        set_(OBS_STATE, lambda s: s[:, :5]),
        ValueError,
        "width 5 but the policy was trained with 8",
    ),
    (
        "batch of size 0",
        lambda b: {k: (v[:0] if isinstance(v, torch.Tensor) else v[:0]) for k, v in b.items()},
        ValueError,
        "batch size 0",
    ),
    (
        "task list longer than the batch",
        lambda b: {**b, "task": [*b["task"], "x"]},
        ValueError,
        "3 instructions for a batch of 2",
    ),
    ("task list empty", lambda b: {**b, "task": []}, ValueError, "0 instructions for a batch of 2"),
    ("empty task", lambda b: {**b, "task": ["", b["task"][1]]}, ValueError, "'task' is empty"),
    (
        "DA-CoT value 1e30",
        set_("observation.dacot", lambda v: v.fill_(1e30)),
        ValueError,
        "corrupt annotation",
    ),
]


@pytest.mark.parametrize("case,edit,exc,text", ERRORS, ids=[c[0] for c in ERRORS])
def test_bad_input_is_a_clear_error(built, raw, case, edit, exc, text):
    _, policy, pre = built
    with pytest.raises(exc, match=None) as info:
        batch = pre(edit(dict(raw)))
        policy.forward(batch)
    assert text in str(info.value), f"{case}: {info.value}"


def test_nan_action_is_an_error_with_the_frames_and_no_weight_changes(built, raw):
    _, policy, pre = built
    batch = pre(dict(raw))
    batch[ACTION] = batch[ACTION].clone()
    batch[ACTION][1, 0, 2] = float("nan")
    before = copy.deepcopy(policy.state_dict())
    with pytest.raises(ValueError, match=r"action: non-finite targets at \[\(0, 1\)\]"):
        policy.forward(batch)
    after = policy.state_dict()
    assert all(torch.equal(before[k], after[k]) for k in before)


def test_a_nan_loss_never_reaches_the_optimizer(built, raw):
    _, policy, pre = built
    batch = pre(dict(raw))
    weight = policy.model.expert.parameters().__next__()
    saved = weight.detach().clone()
    with torch.no_grad():
        weight.fill_(float("nan"))  # what a poisoned weight would do to the next loss
    try:
        with pytest.raises(FloatingPointError, match=r"non-finite loss terms \['loss', 'flow_loss'"):
            policy.forward(batch)
    finally:
        with torch.no_grad():
            weight.copy_(saved)


def test_handled_inputs_have_their_one_meaning(built, raw):
    _, policy, pre = built
    ref = pre(dict(raw))
    as_uint8 = dict(raw)
    as_uint8[IMG] = (raw[IMG] * 255).round().to(torch.uint8)
    out = pre(as_uint8)
    assert out[IMG].dtype == torch.float32 and torch.allclose(out[IMG], ref[IMG], atol=0.5 / 255)
    as_f64 = pre({**raw, IMG: raw[IMG].double(), DEPTH: raw[DEPTH].double()})
    assert as_f64[IMG].dtype == torch.float32 and torch.allclose(as_f64[IMG], ref[IMG])
    as_mm = pre({**raw, DEPTH: raw[DEPTH] * 1000})  # LeRobot's default decoding: millimetres
    assert torch.allclose(as_mm[DEPTH], ref[DEPTH])
    invalid = raw[DEPTH].clone()
    invalid[:, :, 10:20] = 0.01  # LeRobot's decoded invalid return (its codec's lowest code)
    out = pre({**raw, DEPTH: invalid})[DEPTH]
    r = out.shape[-1] // raw[DEPTH].shape[-1]  # the preprocessor resizes to the model resolution
    assert (out[:, :, 10 * r : 20 * r] == 0).all() and (out[:, :, 20 * r :] > 0.5).all()
    for one in (raw["task"][0], raw["task"][:1]):  # one instruction for the whole batch
        tokens = pre({**raw, "task": one})["observation.language.tokens"]
        assert torch.equal(tokens[1], ref["observation.language.tokens"][0])


def test_wrong_intrinsics_in_the_config_and_stage_two_without_annotations_fail_at_setup(dataset, tmp_path):
    with pytest.raises(ValueError, match=r"--policy.intrinsics\['front'\]"):
        GSTVLAConfig.tiny(device="cpu", intrinsics={"front": [[100.0, 0, 32], [0, 100.0, 32]]})
    with pytest.raises(ValueError, match=r"--policy.intrinsics\['front'\]"):
        GSTVLAConfig.tiny(
            device="cpu", intrinsics={"front": [[float("nan"), 0, 32], [0, 100.0, 32], [0, 0, 1]]}
        )
    root = tmp_path / "plain"
    make_dataset(root, episodes=1, frames=4, with_dacot=False)
    plain = LeRobotDataset("local/synthetic_rgbd", root=root, depth_output_unit="m")
    with pytest.raises(ValueError, match="gstvla-annotate"):
        make_policy(GSTVLAConfig.tiny(device="cpu", push_to_hub=False, stage=2), ds_meta=plain.meta)
    no_cot = GSTVLAConfig.tiny(device="cpu", push_to_hub=False, stage=2)
    no_cot.reasoning = replace(no_cot.reasoning, use_cot=False)
    make_policy(no_cot, ds_meta=plain.meta)  # the no-DA-CoT ablation needs no annotations
    assert K.shape == (3, 3)


def test_a_task_that_is_not_a_string_is_named(built, raw):
    _, _, pre = built
    with pytest.raises(TypeError, match=r"'task' is int 123; GST-VLA needs the instruction as a string"):
        pre({**raw, "task": 123})


def test_a_config_without_an_action_output_is_refused_before_the_model_is_built(dataset):
    from lerobot.configs.types import FeatureType, PolicyFeature

    cfg = GSTVLAConfig.tiny(device="cpu", push_to_hub=False, intrinsics={"front": K.tolist()})
    cfg.input_features = {
        IMG: PolicyFeature(FeatureType.VISUAL, (3, SIZE, SIZE)),
        DEPTH: PolicyFeature(FeatureType.VISUAL, (1, SIZE, SIZE)),
        OBS_STATE: PolicyFeature(FeatureType.STATE, (8,)),
    }
    cfg.output_features = {"robot.command": PolicyFeature(FeatureType.ACTION, (7,))}
    with pytest.raises(ValueError, match=r"needs the output feature 'action'.*\['robot.command'\]"):
        cfg.validate_features()
