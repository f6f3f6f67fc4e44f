"""A trained policy acting in a simulated env step by step, as ``lerobot-eval`` runs it; the rollouts of
``gstvla-record --policy.path`` (DAgger, recovery) and of ``python -m lerobot_gstvla.experiments.handover``."""

from __future__ import annotations

import numpy as np
from lerobot.configs.policies import PreTrainedConfig
from lerobot.envs.configs import EnvConfig

from lerobot_gstvla.keys import ACTION


class PolicyDriver:
    """A trained policy acting in one env as ``lerobot-eval`` runs it: the env's and the checkpoint's
    processors around ``select_action``, whose action queue executes a chunk over several steps."""

    def __init__(self, policy_cfg: PreTrainedConfig, env_cfg: EnvConfig):
        import torch
        from lerobot.envs import make_env_pre_post_processors
        from lerobot.policies import make_pre_post_processors
        from lerobot.policies.factory import get_policy_class

        path = str(policy_cfg.pretrained_path)
        self.policy = get_policy_class(policy_cfg.type).from_pretrained(path, config=policy_cfg).eval()
        self.pre, self.post = make_pre_post_processors(
            policy_cfg,
            pretrained_path=path,
            preprocessor_overrides={"device_processor": {"device": str(self.policy.config.device)}},
        )
        self.env_pre, self.env_post = make_env_pre_post_processors(env_cfg=env_cfg, policy_cfg=policy_cfg)
        self._torch = torch

    def reset(self) -> None:
        for part in (self.policy, self.pre, self.post):
            part.reset()

    def act(self, obs: dict, task: str) -> np.ndarray:
        """The policy's action (env units) for one env's unbatched observation."""
        from lerobot.envs import preprocess_observation
        from lerobot.processor import policy_output_to_transition, transition_to_policy_action

        batched = {
            k: {c: v[None] for c, v in x.items()} if isinstance(x, dict) else x[None] for k, x in obs.items()
        }
        batch = self.pre(self.env_pre({**preprocess_observation(batched), "task": [task]}))
        with self._torch.inference_mode():
            action = transition_to_policy_action(
                policy_output_to_transition(self.policy.select_action(batch))
            )
        action = self.env_post({ACTION: self.post(action)})[ACTION]
        return action[0].cpu().numpy().astype(np.float64)
