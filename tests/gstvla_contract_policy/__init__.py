"""A test-only LeRobot policy, ``--policy.type=gstvla_contract``, for running the real ``lerobot-eval``.

It commands zero motion, and on every call checks that the batch carries the RGB-D contract of the
envs for each camera ``<cam>`` of its input features: ``observation.images.<cam>`` (B, 3, H, W) in
[0, 1], ``observation.images.<cam>_depth`` (B, 1, H, W) metres with valid pixels and no far-plane values,
``observation.intrinsics.<cam>`` (B, 3, 3) of a centred camera with square pixels (|fx| = fy; LIBERO's
Hub orientation mirrors the image, so fx < 0 there), ``observation.state`` and one ``task`` per env.
LeRobot 0.7 admits a policy to ``lerobot-eval`` by the features of its checkpoint: write one with
:func:`save_contract_checkpoint` and pass ``--policy.path`` with ``tests/`` on PYTHONPATH.
"""

from dataclasses import dataclass

import torch
from lerobot.configs import PreTrainedConfig
from lerobot.optim.optimizers import AdamWConfig
from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot.processor import PolicyProcessorPipeline
from lerobot.processor.converters import (
    batch_to_transition,
    policy_action_to_transition,
    transition_to_batch,
    transition_to_policy_action,
)


@PreTrainedConfig.register_subclass("gstvla_contract")
@dataclass
class GstvlaContractConfig(PreTrainedConfig):
    device: str = "cpu"
    push_to_hub: bool = False

    @property
    def observation_delta_indices(self):
        return None

    @property
    def action_delta_indices(self):
        return None

    @property
    def reward_delta_indices(self):
        return None

    def get_optimizer_preset(self):
        return AdamWConfig(lr=1e-4)

    def get_scheduler_preset(self):
        return None

    def validate_features(self):
        pass


class GstvlaContractPolicy(PreTrainedPolicy):
    config_class = GstvlaContractConfig
    name = "gstvla_contract"

    def __init__(self, config, **kwargs):
        super().__init__(config)
        self.calls = 0
        # One stored tensor, so the policy has a model.safetensors like any LeRobot checkpoint.
        self.register_buffer(
            "zero_action",
            torch.zeros(config.output_features["action"].shape if config.output_features else (0,)),
        )

    def get_optim_params(self):
        return []

    def reset(self):
        pass

    def forward(self, batch):
        raise RuntimeError("gstvla_contract is an evaluation-only test policy; it has nothing to train")

    def predict_action_chunk(self, batch, **kwargs):
        return self.select_action(batch)[:, None]

    def select_action(self, batch, **kwargs):
        prefix = "observation.images."
        cams = [
            k.removeprefix(prefix)
            for k in self.config.input_features
            if k.startswith(prefix) and not k.endswith("_depth")  # LeRobot's depth map of a camera
        ]
        assert cams, f"no camera among the input features {list(self.config.input_features)}"
        for cam in cams:
            rgb, depth = batch[f"observation.images.{cam}"], batch[f"observation.images.{cam}_depth"]
            K = batch[f"observation.intrinsics.{cam}"]
            b, _, h, w = rgb.shape
            assert rgb.shape[1] == 3 and rgb.min() >= 0.0 and rgb.max() <= 1.0, rgb.shape
            assert depth.shape == (b, 1, h, w) and (depth > 0.3).float().mean() > 0.5, depth.shape
            assert depth.max() < 10.0, f"far-plane depth leaked: {depth.max()}"
            assert K.shape == (b, 3, 3) and torch.allclose(K[:, 0, 0].abs(), K[:, 1, 1]), K
            assert torch.allclose(K[:, :2, 2], torch.tensor([w / 2, h / 2]).expand(b, 2)), K
        state = batch["observation.state"]
        assert state.shape == (b, self.config.input_features["observation.state"].shape[0]), state.shape
        assert len(batch["task"]) == b and all(batch["task"]), batch["task"]
        self.calls += 1
        return self.zero_action.expand(b, -1).clone()


def make_gstvla_contract_pre_post_processors(config, dataset_stats=None):
    from lerobot.processor import DeviceProcessorStep, RenameObservationsProcessorStep

    # the two steps lerobot-eval overrides by name when it loads a checkpoint's processors
    pre = PolicyProcessorPipeline(
        steps=[RenameObservationsProcessorStep(rename_map={}), DeviceProcessorStep("cpu")],
        name="policy_preprocessor",
        to_transition=batch_to_transition,
        to_output=transition_to_batch,
    )
    post = PolicyProcessorPipeline(
        steps=[],
        name="policy_postprocessor",
        to_transition=policy_action_to_transition,
        to_output=transition_to_policy_action,
    )
    return pre, post


def save_contract_checkpoint(path, camera: str, height: int, width: int, state_dim: int, action_dim: int):
    """A gstvla_contract checkpoint for an RGB-D env (lerobot-eval admits a policy by its saved features)."""
    from lerobot.configs import FeatureType, PolicyFeature

    cfg = GstvlaContractConfig(
        input_features={
            f"observation.images.{camera}": PolicyFeature(FeatureType.VISUAL, (3, height, width)),
            f"observation.images.{camera}_depth": PolicyFeature(FeatureType.VISUAL, (1, height, width)),
            f"observation.intrinsics.{camera}": PolicyFeature(FeatureType.STATE, (3, 3)),
            "observation.state": PolicyFeature(FeatureType.STATE, (state_dim,)),
        },
        output_features={"action": PolicyFeature(FeatureType.ACTION, (action_dim,))},
    )
    GstvlaContractPolicy(cfg).save_pretrained(path)
    for part in make_gstvla_contract_pre_post_processors(cfg):
        part.save_pretrained(path)
    return path
