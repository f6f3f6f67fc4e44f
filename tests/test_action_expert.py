"""docs/method.md §6: the MoE flow-matching action expert (tiny configs, CPU, seconds)."""

import os
import tempfile

import pytest
import torch
import torch.distributed as dist
from torch import nn

from lerobot_gstvla.model.action_expert import FlowMatchingActionExpert, MoEFeedForward, feed_forward
from lerobot_gstvla.model.config import ActionExpertConfig

A, S, C = 3, 5, 24  # action, state, context widths of the tiny tests


def tiny_cfg(**kw) -> ActionExpertConfig:
    base = {
        "width": 32,
        "num_layers": 2,
        "num_heads": 4,
        "num_experts": 4,
        "top_k": 2,
        "expert_hidden": 64,
        "chunk_size": 6,
    }
    return ActionExpertConfig(**{**base, **kw})


def conditioning(b: int, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    state = torch.randn(b, S, generator=g)
    context = torch.randn(b, 7, C, generator=g)
    context_mask = torch.ones(b, 7, dtype=torch.bool)
    context_mask[:, 5:] = False
    action_tokens = torch.randn(b, 3, C, generator=g)
    return state, context, context_mask, action_tokens


def test_flow_matching_learns_state_conditional_target():
    torch.manual_seed(0)
    expert = FlowMatchingActionExpert(tiny_cfg(), A, S, C)
    targets = torch.tensor([[0.8, -0.5, 0.3], [-0.6, 0.4, -0.9]])[:, None, :].expand(2, 6, A)  # (2, T, A)
    states = torch.eye(2, S) * 2  # two distinct proprio states
    _, context, context_mask, action_tokens = conditioning(2)
    opt = torch.optim.Adam(expert.parameters(), lr=3e-3)
    decay = torch.optim.lr_scheduler.MultiStepLR(opt, milestones=[200], gamma=0.2)
    b = 64
    pick = torch.arange(b) % 2
    pad = torch.zeros(b, 6, dtype=torch.bool)
    args = (states[pick], context[pick], context_mask[pick], action_tokens[pick])
    losses = []
    for _ in range(300):
        loss, aux = expert.loss(targets[pick], pad, *args)
        opt.zero_grad()
        (loss + aux["load_balance_loss"]).backward()
        opt.step()
        decay.step()
        losses.append(loss.item())
    first, last = sum(losses[:10]) / 10, sum(losses[-10:]) / 10
    assert last < first / 20, (first, last)
    torch.manual_seed(1)
    chunks = expert.sample(states, context, context_mask, action_tokens)  # (2, T, A)
    assert chunks.shape == (2, 6, A)
    assert (chunks - targets).abs().max() < 0.1  # the two targets are >= 0.9 apart per dim


def test_padded_steps_do_not_change_the_loss():
    torch.manual_seed(0)
    expert = FlowMatchingActionExpert(tiny_cfg(), A, S, C)
    b, t = 3, 6
    actions, noise = torch.randn(b, t, A), torch.randn(b, t, A)
    time = torch.tensor([0.2, 0.5, 0.9])
    pad = torch.zeros(b, t, dtype=torch.bool)
    pad[:, 4:] = True
    cond = conditioning(b)
    loss, _ = expert.loss(actions, pad, *cond, noise=noise, time=time)
    changed_actions, changed_noise = actions.clone(), noise.clone()
    changed_actions[:, 4:] += 100.0
    changed_noise[:, 4:] = -7.0
    loss_changed, _ = expert.loss(changed_actions, pad, *cond, noise=changed_noise, time=time)
    loss_truncated, _ = expert.loss(actions[:, :4], pad[:, :4], *cond, noise=noise[:, :4], time=time)
    torch.testing.assert_close(loss_changed, loss)
    torch.testing.assert_close(loss_truncated, loss)
    # and the padded steps do count when not marked as padding
    loss_unmasked, _ = expert.loss(
        changed_actions, torch.zeros_like(pad), *cond, noise=changed_noise, time=time
    )
    assert loss_unmasked > 10 * loss


@pytest.mark.parametrize("dispatch", ["sparse", "dense"])
def test_moe_with_identical_experts_equals_dense_ffn(dispatch):
    torch.manual_seed(0)
    moe = MoEFeedForward(16, 40, num_experts=5, top_k=2, dispatch=dispatch)
    dense = feed_forward(16, 40)
    for expert in moe.experts:
        expert.load_state_dict(dense.state_dict())
    x = torch.randn(2, 9, 16)
    y, balance = moe(x)
    torch.testing.assert_close(y, dense(x))
    assert torch.isfinite(balance)


def test_sparse_and_dense_dispatch_agree():
    torch.manual_seed(0)
    sparse = MoEFeedForward(16, 40, num_experts=6, top_k=2, dispatch="sparse")
    dense = MoEFeedForward(16, 40, num_experts=6, top_k=2, dispatch="dense")
    dense.load_state_dict(sparse.state_dict())
    x = torch.randn(4, 11, 16)
    (ys, bs), (yd, bd) = sparse(x), dense(x)
    torch.testing.assert_close(ys, yd)
    torch.testing.assert_close(bs, bd)


def test_load_balance_is_one_for_uniform_routing_and_higher_when_collapsed():
    moe = MoEFeedForward(8, 16, num_experts=4, top_k=2, dispatch="sparse")
    nn.init.zeros_(moe.gate.weight)  # uniform probabilities; topk ties pick experts 0, 1
    _, balance = moe(torch.randn(10, 8))
    torch.testing.assert_close(balance, torch.tensor(1.0))  # E * (1/2 * 1/4 * 2) = 1
    with torch.no_grad():
        moe.gate.weight[0, 0] = 100.0
    _, collapsed = moe(torch.rand(50, 8) + 0.5)  # expert 0 takes every token with probability ~1
    assert collapsed > 1.9  # E * (f_0 = 1/2) * (P_0 ~ 1) = 2


def starve_expert(expert: FlowMatchingActionExpert, idle: int):
    """Forward hooks on every gate that push expert ``idle``'s logit to -1e4: it gets no token."""

    def hook(_module, _inputs, logits):
        return logits - 1e4 * nn.functional.one_hot(torch.tensor(idle), logits.shape[-1]).to(logits)

    return [layer.ffn.gate.register_forward_hook(hook) for layer in expert.layers]


@pytest.mark.parametrize("dispatch", ["sparse", "dense"])
def test_expert_with_no_token_still_gets_a_gradient(dispatch):
    torch.manual_seed(0)
    expert = FlowMatchingActionExpert(tiny_cfg(moe_dispatch=dispatch), A, S, C)
    starve_expert(expert, idle=1)
    routed = []
    for layer in expert.layers:
        layer.ffn.gate.register_forward_hook(lambda m, i, o: routed.append(o.topk(2, dim=-1).indices))
    b = 4
    loss, aux = expert.loss(torch.randn(b, 6, A), torch.zeros(b, 6, dtype=torch.bool), *conditioning(b))
    (loss + aux["load_balance_loss"]).backward()
    assert all((idx != 1).all() for idx in routed)  # expert 1 received no token in any layer
    missing = [n for n, p in expert.named_parameters() if p.grad is None]
    assert missing == []
    for layer in expert.layers:
        for p in layer.ffn.experts[1].parameters():
            assert torch.count_nonzero(p.grad) == 0  # exact-zero contribution
        assert all(torch.count_nonzero(p.grad) > 0 for p in layer.ffn.experts[0].parameters())


def ddp_two_steps(module: nn.Module, make_loss) -> None:
    """Two optimisation steps under DDP(find_unused_parameters=False), world size 1 (gloo)."""
    with tempfile.TemporaryDirectory() as tmp:
        dist.init_process_group(
            "gloo", init_method=f"file://{os.path.join(tmp, 'store')}", rank=0, world_size=1
        )
        try:
            ddp = nn.parallel.DistributedDataParallel(module, find_unused_parameters=False)
            for _ in range(2):
                make_loss(ddp).backward()
        finally:
            dist.destroy_process_group()


def test_ddp_without_find_unused_parameters_survives_an_idle_expert():
    torch.manual_seed(0)
    expert = FlowMatchingActionExpert(tiny_cfg(), A, S, C)
    starve_expert(expert, idle=2)
    b = 2
    batch = (torch.randn(b, 6, A), torch.zeros(b, 6, dtype=torch.bool), *conditioning(b))

    class TrainingLoss(nn.Module):  # DDP hooks run around forward(): make it the training loss
        def __init__(self):
            super().__init__()
            self.expert = expert

        def forward(self, *inputs):
            loss, aux = self.expert.loss(*inputs)
            return loss + aux["load_balance_loss"]

    ddp_two_steps(TrainingLoss(), lambda ddp: ddp(*batch))

    # the check has teeth: a parameter that really is unused makes DDP fail on the next step
    class Unused(nn.Module):
        def __init__(self):
            super().__init__()
            self.used, self.unused = nn.Linear(3, 1), nn.Linear(3, 1)

        def forward(self, x):
            return self.used(x).sum()

    with pytest.raises(RuntimeError, match="reduction"):
        ddp_two_steps(Unused(), lambda ddp: ddp(torch.randn(2, 3)))


def test_paper_config_has_documented_widths_and_parameter_count():
    cfg = ActionExpertConfig()
    assert (cfg.width, cfg.num_layers, cfg.num_experts, cfg.top_k, cfg.expert_hidden) == (512, 6, 8, 2, 2048)
    d, h, e, t, a, s, c = 512, 2048, 8, 10, 7, 7, 896  # c: d_vlm of Qwen2.5-0.5B

    def attn(kv):
        return (d * d + d) * 2 + kv * 2 * d + 2 * d  # q, out, kv

    layer = 3 * 2 * d + attn(d) + 2 * attn(c) + d * e + e * (d * h + h + h * d + d)
    top = (s * d + d) + (a * d + d) + 2 * (d * d + d) + (t + 1) * d + 2 * d + (d * a + a)
    expert = FlowMatchingActionExpert(cfg, a, s, c)
    count = sum(p.numel() for p in expert.parameters())
    assert count == 6 * layer + top == 125_002_759
    experts_per_layer = sum(p.numel() for p in expert.layers[0].ffn.experts.parameters())
    active = count - 6 * experts_per_layer * (e - cfg.top_k) // e
    assert active == 49_413_127  # parameters touched per token with top-2 routing


def test_ablations_dense_ffn_and_no_action_stream():
    torch.manual_seed(0)
    dense = FlowMatchingActionExpert(tiny_cfg(use_moe=False), A, S, C)
    assert not any("gate" in n for n, _ in dense.named_parameters())
    no_stream = FlowMatchingActionExpert(tiny_cfg(use_action_stream=False), A, S, C)
    assert all(layer.cross_action is None for layer in no_stream.layers)
    state, context, context_mask, action_tokens = conditioning(2)
    noise = torch.randn(2, 6, A)
    out = no_stream.sample(state, context, context_mask, action_tokens, noise=noise)
    other = no_stream.sample(state, context, context_mask, action_tokens * 5 + 1, noise=noise)
    torch.testing.assert_close(out, other)  # L_action is ignored
    full = FlowMatchingActionExpert(tiny_cfg(), A, S, C)
    assert not torch.allclose(
        full.sample(state, context, context_mask, action_tokens, noise=noise),
        full.sample(state, context, context_mask, action_tokens * 5 + 1, noise=noise),
    )
    loss, aux = dense.loss(
        torch.randn(2, 6, A), torch.zeros(2, 6, dtype=torch.bool), state, context, context_mask, action_tokens
    )
    assert aux["load_balance_loss"] == 0 and torch.isfinite(loss)


def test_sample_is_an_euler_integration_with_the_configured_steps():
    torch.manual_seed(0)
    expert = FlowMatchingActionExpert(tiny_cfg(num_inference_steps=4), A, S, C)
    cond = conditioning(2)
    noise = torch.randn(2, 6, A)
    memory = expert.project_memory(cond[1], cond[3])
    x = noise.clone()
    for i in range(4):  # da/dt = v from t = 0 (noise) to t = 1 (data)
        v, _ = expert.velocity(x, torch.full((2,), i / 4), cond[0], memory, cond[2])
        x = x + 0.25 * v
    torch.testing.assert_close(expert.sample(*cond, noise=noise), x)
    assert expert.sample(*cond, noise=noise, num_steps=1).shape == (2, 6, A)


def test_sample_noise_scale_scales_the_starting_noise():
    """sample_noise_scale=0.5 starts the ODE from 0.5 x the same standard normal draw; 0 starts it from
    zeros, so two samples of one observation are the same chunk."""
    torch.manual_seed(0)
    cond = conditioning(2)
    half = FlowMatchingActionExpert(tiny_cfg(sample_noise_scale=0.5), A, S, C)
    torch.manual_seed(1)
    drawn = torch.randn(2, 6, A)
    torch.manual_seed(1)
    torch.testing.assert_close(half.sample(*cond), half.sample(*cond, noise=0.5 * drawn))
    zero = FlowMatchingActionExpert(tiny_cfg(sample_noise_scale=0.0), A, S, C)
    first, second = zero.sample(*cond), zero.sample(*cond)
    torch.testing.assert_close(first, second)
    torch.testing.assert_close(first, zero.sample(*cond, noise=torch.zeros(2, 6, A)))
    plain = FlowMatchingActionExpert(tiny_cfg(), A, S, C)
    assert not torch.allclose(plain.sample(*cond), plain.sample(*cond))  # a fresh draw each call


def test_beta_time_sampling_puts_mass_near_noise():
    expert = FlowMatchingActionExpert(tiny_cfg(), A, S, C)
    torch.manual_seed(0)
    t = expert.sample_time(20000, torch.device("cpu"))
    assert t.min() >= 0 and t.max() <= 1 - expert.cfg.time_min + 1e-6
    # noise level 1 - t ~ Beta(1.5, 1) * 0.999 + 0.001 has mean 0.6 * 0.999 + 0.001
    assert abs(t.mean().item() - (1 - 0.6 * 0.999 - 0.001)) < 0.01
    uniform = FlowMatchingActionExpert(tiny_cfg(time_sampling="uniform"), A, S, C)
    assert abs(uniform.sample_time(20000, torch.device("cpu")).mean().item() - 0.5) < 0.01
