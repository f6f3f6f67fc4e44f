"""The frozen-feature cache: the same losses and gradients as encoding every step, fewer encoder calls,
and an image that changed under the same frame index is encoded again."""

from __future__ import annotations

import pytest
import torch
from lerobot.policies.factory import make_policy, make_pre_post_processors
from synthetic_data import synthetic_dataset

import lerobot_policy_gstvla  # noqa: F401
from lerobot_gstvla.model.encoders import FrozenFeatureCache
from lerobot_gstvla.policy.configuration_gstvla import GSTVLAConfig


@pytest.fixture(scope="module")
def batches(tmp_path_factory):
    ds = synthetic_dataset(tmp_path_factory.mktemp("ds") / "synthetic", episodes=2, frames=8)
    loader = torch.utils.data.DataLoader(ds, batch_size=4, shuffle=False)
    return ds, list(loader)[:2]


def test_cached_training_steps_equal_uncached_ones(batches):
    ds, raw = batches
    losses, grads = {}, {}
    for mb in (0, 64):
        torch.manual_seed(0)
        cfg = GSTVLAConfig.tiny(device="cpu", push_to_hub=False, feature_cache_mb=mb)
        policy = make_policy(cfg, ds_meta=ds.meta)
        pre, _ = make_pre_post_processors(cfg, dataset_stats=ds.meta.stats)
        calls = []
        policy.model.semantic_encoder.register_forward_hook(
            lambda m, i, o, calls=calls: calls.append(i[0].shape[0])
        )
        out = []
        for epoch in range(2):
            for b in raw:
                torch.manual_seed(epoch)  # the same flow noise and time in both runs
                loss, _ = policy.forward(pre(dict(b)))
                out.append(float(loss.detach()))
        policy.zero_grad()
        torch.manual_seed(5)
        policy.forward(pre(dict(raw[0])))[0].backward()
        grads[mb] = torch.cat([p.grad.flatten() for p in policy.parameters() if p.grad is not None])
        losses[mb] = out
        if mb:  # 8 distinct frames: encoded once each, every later visit served from the cache
            assert sum(calls) == 8 and policy.model.feature_cache.hits == 16 - 8 + 4
        else:
            assert sum(calls) == 16 + 4
    assert losses[0] == pytest.approx(losses[64], abs=1e-6)
    assert torch.allclose(grads[0], grads[64], atol=1e-6)


def test_a_changed_image_is_encoded_again_and_the_budget_is_kept():
    calls = []

    def encode(images):
        calls.append(images.shape[0])
        return (images.mean(dim=(2, 3)),)

    cache = FrozenFeatureCache(max_bytes=3 * 3 * 4)  # room for 3 rows of 3 float32 features
    images = torch.rand(4, 3, 8, 8)
    ids = torch.arange(4)
    (first,) = cache(ids, images, encode, "semantic")
    assert calls == [4] and len(cache.entries) == 3 and cache.bytes == 36  # the 4th frame does not fit
    (again,) = cache(ids, images, encode, "semantic")
    assert calls == [4, 1] and torch.equal(first, again)  # only the frame that did not fit is encoded
    jittered = images.clone()
    jittered[1] = (jittered[1] * 1.1).clamp(0, 1)  # an augmentation of frame 1
    (out,) = cache(ids, jittered, encode, "semantic")
    assert calls == [4, 1, 2]  # frames 1 and 3
    assert torch.allclose(out[1], jittered[1].mean(dim=(1, 2))) and not torch.allclose(out[1], first[1])
    (other,) = cache(ids[:1], images[:1], lambda im: (im.sum(dim=(2, 3)),), "other")
    assert calls == [4, 1, 2] and torch.allclose(other[0], images[0].sum(dim=(1, 2)))  # tags never mix
