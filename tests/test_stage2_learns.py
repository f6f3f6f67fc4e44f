"""Stage 2 as the policy runs it (``apply_stage`` and ``get_optim_params``) learns the DA-CoT.

With a randomly initialised LM, a frozen tied embedding/head and a frozen final norm cap the logits, so
the DA-CoT loss cannot fall below about 4.4 nats per token; such an LM trains its base weights from
stage 2 on (``stage2_train_lm_base``, resolved from whether the LM has pretrained weights). An LM loaded
by name keeps the paper's stage 2: its base stays frozen.
"""

from __future__ import annotations

from dataclasses import replace

import pytest
import torch
from lerobot.policies.factory import make_policy, make_pre_post_processors

import lerobot_policy_gstvla  # noqa: F401
from lerobot_gstvla.dacot.schema import DaCoT

FROZEN_HEAD_FLOOR = 4.4  # nats per token, measured for the tiny preset's frozen random head


@pytest.fixture(scope="module")
def dataset(synthetic_train):
    return synthetic_train


def roles_trainable(policy) -> dict[str, bool]:
    out: dict[str, bool] = {}
    for role, p in policy.parameter_roles().values():
        out[role] = out.get(role, False) or p.requires_grad
    return out


def test_random_lm_trains_its_base_in_stage_two_and_a_pretrained_one_does_not(dataset, tmp_path, tiny_config):
    torch.manual_seed(0)
    tiny = tiny_config(stage=2)
    assert tiny.lm_base_trains_in_stage2  # random LM (reasoning.lm_config): base trains from stage 2
    assert roles_trainable(make_policy(tiny, ds_meta=dataset.meta))["lm_base"]

    # The same LM saved to a folder and loaded by name is a pretrained LM: the paper's stage 2.
    from lerobot_gstvla.model.reasoning import build_language_model

    build_language_model(tiny.reasoning).save_pretrained(tmp_path / "lm")
    pretrained = tiny_config(
        stage=2, reasoning=replace(tiny.reasoning, lm_name=str(tmp_path / "lm"), lm_config=None)
    )
    assert not pretrained.lm_base_trains_in_stage2
    roles = roles_trainable(make_policy(pretrained, ds_meta=dataset.meta))
    assert not roles["lm_base"] and roles["lm_lora"] and roles["cot_cross_attention"]
    forced = replace(pretrained, stage2_train_lm_base=True)  # the field overrides the rule
    assert forced.lm_base_trains_in_stage2


def test_stage_two_trainable_set_learns_the_dacot_below_the_frozen_head_floor(dataset, tiny_config):
    torch.manual_seed(0)
    cfg = tiny_config(stage=2)
    policy = make_policy(cfg, ds_meta=dataset.meta)
    pre, _ = make_pre_post_processors(cfg, dataset_stats=dataset.meta.stats)
    optim = torch.optim.AdamW([{**g, "lr": 2e-3} for g in policy.get_optim_params()], weight_decay=0.0)
    loader = torch.utils.data.DataLoader(
        dataset, batch_size=8, shuffle=True, generator=torch.Generator().manual_seed(0)
    )
    batches = [pre(b) for _, b in zip(range(3), loader, strict=False)]
    policy.train()
    losses = []
    for step in range(150):
        loss, terms = policy.forward(batches[step % len(batches)])
        optim.zero_grad()
        loss.backward()
        optim.step()
        losses.append(terms["cot_loss"])
    assert losses[0] > FROZEN_HEAD_FLOOR  # starts near uniform over the vocabulary
    assert sum(losses[-10:]) / 10 < 0.5 * FROZEN_HEAD_FLOOR, losses[-10:]
    policy.eval()
    b = batches[0]
    policy.predict_action_chunk(b)
    complete = []
    for vec, valid, result in zip(
        b["observation.dacot"], b["observation.dacot_valid"], policy.last_cot_parsed, strict=True
    ):
        truth = DaCoT.from_vector(vec.numpy(), valid.numpy())
        expected = [f for f, v in vars(truth).items() if v is not None]
        if expected:  # every annotated field is read back from the greedy text
            complete.append(all(getattr(result.record, f) is not None for f in expected))
    assert complete and sum(complete) >= 0.75 * len(complete), policy.last_cot[:2]
