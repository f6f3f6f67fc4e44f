"""What LeRobot 0.7.1 adds around the policy: real-time chunking, the model dtype, LeRobot's queue
helpers, and the checkpoint checks of lerobot-eval (tiny preset, in process)."""

from __future__ import annotations

import pytest
import torch
from lerobot.envs import validate_checkpoint
from lerobot.policies.factory import make_policy, make_pre_post_processors
from lerobot.policies.rtc.configuration_rtc import RTCConfig
from synthetic_data import ACTION_DIM

import lerobot_policy_gstvla  # noqa: F401  (registers the plugin as LeRobot would)
from lerobot_gstvla.keys import OBS_DACOT, OBS_DACOT_VALID
from lerobot_gstvla.policy.configuration_gstvla import GSTVLAConfig

CHUNK = 10


@pytest.fixture(scope="module")
def dataset(synthetic_train):
    return synthetic_train


def build(dataset, **kw):
    torch.manual_seed(0)
    cfg = GSTVLAConfig.tiny(device="cpu", push_to_hub=False, **kw)
    policy = make_policy(cfg, ds_meta=dataset.meta)
    pre, post = make_pre_post_processors(cfg, dataset_stats=dataset.meta.stats)
    return policy, pre, post


def batch(dataset, pre, n=2):
    return pre(next(iter(torch.utils.data.DataLoader(dataset, batch_size=n, shuffle=False))))


def test_training_only_dacot_targets_are_not_input_features(dataset):
    policy, _, _ = build(dataset, stage=2)
    assert OBS_DACOT in dataset.meta.features and OBS_DACOT_VALID in dataset.meta.features
    assert (
        OBS_DACOT not in policy.config.input_features and OBS_DACOT_VALID not in policy.config.input_features
    )
    assert "observation.images.front_depth" in policy.config.input_features  # real inputs stay


def test_checkpoint_passes_lerobot_evals_check_on_an_env_of_another_resolution(dataset):
    """The checkpoint is trained at 64 px; the env renders 96 px. Depth is typed as an image by the
    env processor, so only its channels must match (the preprocessor resizes it)."""
    from lerobot.envs import make_env

    from lerobot_gstvla.envs.configs import GstvlaFetchEnvConfig

    policy, _, _ = build(dataset)
    env_cfg = GstvlaFetchEnvConfig(task="reach", observation_height=96, observation_width=96)
    envs = make_env(env_cfg, n_envs=1)
    try:
        descriptor = envs["reach"][0].descriptor
        pre, post = env_cfg.get_env_processors()
        validate_checkpoint(descriptor, policy.config, {}, env_preprocessor=pre, env_postprocessor=post)
        with pytest.raises(
            ValueError, match="observation.images.front_depth"
        ):  # without it, depth must match exactly
            validate_checkpoint(descriptor, policy.config, {})
    finally:
        envs["reach"][0].close()


def test_queue_helpers_of_lerobot_see_the_policy_queue(dataset):
    policy, pre, _ = build(dataset)  # n_action_steps = 5
    b = batch(dataset, pre)
    policy.reset()
    policy.select_action(b)
    assert policy.count_queued_actions() == policy.config.n_action_steps - 1
    policy.drop_queued_actions()
    assert policy.count_queued_actions() == 0


def test_rtc_prefix_follows_the_previous_chunk_and_plain_sampling_does_not(dataset):
    """RTC guides the first ``inference_delay`` actions of a new chunk towards the leftover of the
    previous one; without RTC the same noise gives a chunk that ignores it."""
    policy, pre, _ = build(dataset, n_action_steps=CHUNK)
    policy.config.rtc_config = RTCConfig(execution_horizon=CHUNK, max_guidance_weight=10.0)
    policy.init_rtc_processor()
    b = batch(dataset, pre, n=1)
    noise = torch.randn(1, CHUNK, ACTION_DIM, generator=torch.Generator().manual_seed(1))
    leftover = torch.linspace(-1.5, 1.5, CHUNK * ACTION_DIM).reshape(
        CHUNK, ACTION_DIM
    )  # far from the policy's
    plain = policy.predict_action_chunk(b, noise=noise)
    guided = policy.predict_action_chunk(b, noise=noise, inference_delay=4, prev_chunk_left_over=leftover)
    no_prev = policy.predict_action_chunk(b, noise=noise, inference_delay=4, prev_chunk_left_over=None)
    d = 4
    err_guided = (guided[0, :d] - leftover[:d]).abs().mean()
    err_plain = (plain[0, :d] - leftover[:d]).abs().mean()
    assert err_plain > 0.5  # the unguided chunk does not follow the leftover
    assert err_guided < 0.25 * err_plain  # the guided one does, within the guidance tolerance
    assert torch.equal(no_prev, plain)  # the first chunk (nothing left over) is the plain flow
    assert torch.isfinite(guided).all() and guided.shape == (1, CHUNK, ACTION_DIM)


def test_rtc_is_declared_as_lerobot_rollout_checks_it(dataset):
    import inspect

    policy, _, _ = build(dataset)
    assert policy.supports_rtc()
    inspect.signature(policy.predict_action_chunk).bind(
        object(), inference_delay=0, prev_chunk_left_over=None
    )
    spec = policy.chunk_inference_spec()
    assert spec is not None


def test_bfloat16_trains_and_acts_close_to_float32(dataset):
    p32, pre, _ = build(dataset, stage=2)
    p16, _, _ = build(dataset, stage=2, dtype=torch.bfloat16)
    p16.load_state_dict(
        {k: v.to(torch.bfloat16) if v.is_floating_point() else v for k, v in p32.state_dict().items()}
    )
    assert {p.dtype for p in p16.parameters()} == {torch.bfloat16}
    b = batch(dataset, pre)
    torch.manual_seed(0)
    loss32, _ = p32.forward(b)
    torch.manual_seed(0)
    loss16, terms16 = p16.forward(b)
    loss16.backward()
    grads = [p.grad for p in p16.parameters() if p.requires_grad]
    assert all(g is not None and g.dtype == torch.bfloat16 and torch.isfinite(g).all() for g in grads)
    assert torch.isfinite(loss16) and abs(loss16.item() - loss32.item()) < 0.05 * abs(loss32.item()) + 0.05
    noise = torch.randn(2, CHUNK, ACTION_DIM, generator=torch.Generator().manual_seed(0))
    a32 = p32.predict_action_chunk(b, noise=noise)
    a16 = p16.predict_action_chunk(b, noise=noise)
    assert a16.dtype == torch.float32 and torch.isfinite(a16).all()
    assert (a16 - a32).abs().max() < 0.1 * a32.abs().max() + 0.05  # bf16 keeps ~3 significant digits
    p16.reset()
    assert torch.isfinite(p16.select_action(b)).all()
