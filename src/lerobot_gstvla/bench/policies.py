"""GST-VLA (tiny preset) beside LeRobot's ACT and Diffusion Policy, same machine, same inputs, same run.

Inputs are those of the ``gstvla_fetch`` env at 128 x 128 (RGB, state 8, action 4; GST-VLA also reads
depth and K and the instruction). All policies are built from their configs with random weights (no
download); batches are already preprocessed (normalised, tokenised), so every row times the policy
alone. Rows per policy:

- ``inference``: one action chunk (``predict_action_chunk``) at batch 1. For GST-VLA it includes the
  DA-CoT generation: random weights do not stop early, so the chain runs to ``COT_TOKENS`` tokens
  (the length of a learned chain on the Fetch tasks, about 60), which the row records.
- ``control step``: ``select_action`` with the policy's own action queue, averaged over whole queue
  cycles (one inference per ``n_action_steps`` steps), and the control rate it allows.
- ``train step``: forward, backward and an AdamW step at batch 8 (GST-VLA: stage 2, all three losses).

ACT is configured as the demo's baseline (chunk 10, 5 actions per inference, as the GST-VLA tiny preset);
Diffusion Policy keeps LeRobot 0.7's defaults (2 observation steps, horizon 64, 32 actions per inference,
100 DDPM steps, no crop).

    python -m lerobot_gstvla.bench.policies [--quick]
"""

from __future__ import annotations

import numpy as np
import torch

from lerobot_gstvla.bench.cli import section_main
from lerobot_gstvla.bench.timing import time_ms
from lerobot_gstvla.envs.configs import STATE_DIM

SIZE, ACTION_DIM, CHUNK = 128, 4, 10  # gstvla_fetch at the demo's image size
COT_TOKENS = 60
INSTRUCTION = "pick up the red cube and place it on the purple target"


def _features(depth: bool):
    from lerobot.configs.types import FeatureType, PolicyFeature

    from lerobot_gstvla.keys import ACTION, OBS_STATE, CameraKeys

    keys = CameraKeys("front")
    inputs = {
        keys.image: PolicyFeature(FeatureType.VISUAL, (3, SIZE, SIZE)),
        OBS_STATE: PolicyFeature(FeatureType.STATE, (STATE_DIM,)),
    }
    if depth:
        inputs[keys.depth] = PolicyFeature(FeatureType.VISUAL, (1, SIZE, SIZE))
        inputs[keys.intrinsics] = PolicyFeature(FeatureType.STATE, (3, 3))
    return inputs, {ACTION: PolicyFeature(FeatureType.ACTION, (ACTION_DIM,))}


def _raw(batch: int, horizon: int, n_obs: int | None = None, gstvla: bool = False) -> dict:
    """A batch of plausible observations (a plane at 0.8 m with a box in front of it) and targets."""
    from lerobot_gstvla.dacot.schema import DaCoT
    from lerobot_gstvla.keys import ACTION, OBS_DACOT, OBS_DACOT_VALID, OBS_STATE, CameraKeys

    g = torch.Generator().manual_seed(0)
    keys = CameraKeys("front")
    lead = (batch,) if n_obs is None else (batch, n_obs)
    out = {
        keys.image: torch.rand(*lead, 3, SIZE, SIZE, generator=g),
        OBS_STATE: torch.randn(*lead, STATE_DIM, generator=g),
        ACTION: torch.randn(batch, horizon, ACTION_DIM, generator=g),
        "action_is_pad": torch.zeros(batch, horizon, dtype=torch.bool),
    }
    if gstvla:
        depth = torch.full((batch, 1, SIZE, SIZE), 0.8)
        depth[:, :, 50:70, 50:70] = 0.72
        f = SIZE / (2 * np.tan(np.deg2rad(43.3) / 2))
        vec, valid = DaCoT(centroid=(0.02, -0.01, 0.72), contact_offset=(0.0, -0.025, 0.0)).to_vector()
        out |= {
            keys.depth: depth,
            keys.intrinsics: torch.tensor([[f, 0, SIZE / 2], [0, f, SIZE / 2], [0, 0, 1.0]]).expand(
                batch, 3, 3
            ),
            OBS_DACOT: torch.from_numpy(vec).float().expand(batch, -1),
            OBS_DACOT_VALID: torch.from_numpy(valid).expand(batch, -1),
            "task": [INSTRUCTION] * batch,
        }
    return out


def _gstvla():
    from dataclasses import replace

    from lerobot_gstvla.policy.configuration_gstvla import GSTVLAConfig
    from lerobot_gstvla.policy.modeling_gstvla import GSTVLAPolicy
    from lerobot_gstvla.policy.processor_gstvla import make_gstvla_pre_post_processors

    inputs, outputs = _features(depth=True)
    cfg = GSTVLAConfig.tiny(
        device="cpu", push_to_hub=False, stage=2, input_features=inputs, output_features=outputs
    )
    cfg.reasoning = replace(cfg.reasoning, max_cot_tokens=COT_TOKENS)
    pre, _ = make_gstvla_pre_post_processors(cfg)

    def batch(n: int, mode: str) -> dict:
        raw = _raw(n, CHUNK, gstvla=True)
        if mode != "train":
            raw = {k: v for k, v in raw.items() if not k.startswith(("action", "observation.dacot"))}
        return pre(raw)

    return GSTVLAPolicy(cfg), batch


def _act():
    from lerobot.policies.act.configuration_act import ACTConfig
    from lerobot.policies.act.modeling_act import ACTPolicy

    inputs, outputs = _features(depth=False)
    cfg = ACTConfig(
        input_features=inputs,
        output_features=outputs,
        chunk_size=CHUNK,
        n_action_steps=5,
        pretrained_backbone_weights=None,
        device="cpu",
        push_to_hub=False,
    )
    return ACTPolicy(cfg), lambda n, mode: _raw(n, CHUNK)


def _diffusion():
    from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig
    from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy

    inputs, outputs = _features(depth=False)
    cfg = DiffusionConfig(
        input_features=inputs,
        output_features=outputs,
        pretrained_backbone_weights=None,
        device="cpu",
        push_to_hub=False,
    )

    def batch(n: int, mode: str) -> dict:  # a chunk and a training step read n_obs_steps frames, a step one
        return _raw(n, cfg.horizon, n_obs=None if mode == "step" else cfg.n_obs_steps)

    return DiffusionPolicy(cfg), batch


POLICIES = {"gstvla (tiny)": _gstvla, "act": _act, "diffusion": _diffusion}


def policy_rows(name: str, repeats: int, train_batch: int = 8) -> list[dict]:
    torch.manual_seed(0)
    policy, batch = POLICIES[name]()
    params = sum(p.numel() for p in policy.parameters()) / 1e6
    policy.eval()
    chunk_obs, obs = batch(1, "chunk"), batch(1, "step")

    def chunk():
        policy.reset()
        with torch.no_grad():
            return policy.predict_action_chunk(chunk_obs)

    infer = time_ms(chunk, repeats)
    steps = policy.config.n_action_steps

    def control_cycle():  # one queue cycle: one inference, then steps - 1 actions from the queue
        policy.reset()
        with torch.no_grad():
            for _ in range(steps):
                policy.select_action(obs)

    cycle = time_ms(control_cycle, repeats)
    per_step = cycle.median_ms / steps
    rows = [
        {"name": f"{name} inference (1 chunk)", "ms": infer.median_ms, "params_m": params},
        {"name": f"{name} control step", "ms": per_step, "hz": 1e3 / per_step, "n_action_steps": steps},
    ]
    if name.startswith("gstvla"):  # the tokens of the chain the timed inferences generated
        text = policy.last_cot[0]
        rows[0]["cot_tokens"] = len(policy.model.tokenizer(text, add_special_tokens=False)["input_ids"])
    policy.train()
    train = batch(train_batch, "train")
    optim = torch.optim.AdamW([p for p in policy.parameters() if p.requires_grad], lr=1e-4)

    def step():
        optim.zero_grad(set_to_none=True)
        loss, _ = policy.forward(train)
        loss.backward()
        optim.step()

    rows.append(
        {
            "name": f"{name} train step (batch {train_batch})",
            "ms": time_ms(step, max(2, repeats // 2)).median_ms,
        }
    )
    return rows


def run(quick: bool = False) -> list[dict]:
    rows = []
    for name in POLICIES:
        rows += policy_rows(name, 2 if quick else 5)
    act_step = next(r["ms"] for r in rows if r["name"] == "act control step")
    for r in rows:
        r["section"] = "policies"
        if r["name"].endswith("control step"):
            r["x_act"] = r["ms"] / act_step
    return rows


if __name__ == "__main__":
    section_main("policies")
