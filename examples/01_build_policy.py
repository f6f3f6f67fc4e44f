"""Build GST-VLA from a preset: the tiny preset as a working policy, and the paper preset on the meta
device to count its parameters per component without allocating them (no weights are downloaded).

    python examples/01_build_policy.py
"""

import torch
from lerobot.configs.types import FeatureType, PolicyFeature

import lerobot_policy_gstvla  # noqa: F401  (registers --policy.type=gstvla, as LeRobot's plugin discovery does)
from lerobot_gstvla.model.gstvla import GSTVLAModel
from lerobot_gstvla.model.presets import paper_model_config
from lerobot_gstvla.policy.configuration_gstvla import GSTVLAConfig
from lerobot_gstvla.policy.modeling_gstvla import GSTVLAPolicy


def millions(module: torch.nn.Module) -> str:
    return f"{sum(p.numel() for p in module.parameters()) / 1e6:9.2f} M"


def per_component(model: GSTVLAModel) -> None:
    for name, child in model.named_children():
        print(f"  {name:18s} {millions(child)}")
    print(f"  {'total':18s} {millions(model)}")


# 1. The tiny preset: features as a dataset or env would give them (make_policy fills them from a dataset).
size = 128
config = GSTVLAConfig.tiny(device="cpu", push_to_hub=False)
config.input_features = {
    "observation.images.front": PolicyFeature(FeatureType.VISUAL, (3, size, size)),
    "observation.images.front_depth": PolicyFeature(FeatureType.VISUAL, (1, size, size)),
    "observation.intrinsics.front": PolicyFeature(FeatureType.STATE, (3, 3)),
    "observation.state": PolicyFeature(FeatureType.STATE, (8,)),
}
config.output_features = {"action": PolicyFeature(FeatureType.ACTION, (4,))}
policy = GSTVLAPolicy(config)
trainable = sum(p.numel() for p in policy.parameters() if p.requires_grad)
print(
    f"tiny preset, stage {config.stage}: camera {config.camera_name!r}, chunk {config.chunk_size}, "
    f"{trainable / 1e6:.2f} M trainable parameters"
)
per_component(policy.model)
for group in policy.get_optim_params():
    print(f"  optimizer group {group['name']:8s} {len(group['params']):4d} tensors, lr {group['lr']:g}")

# 2. The paper preset (SigLIP So400m/14, Qwen2.5-0.5B architecture) with random weights on the meta
#    device: shapes and counts only, no memory.
with torch.device("meta"):
    paper = GSTVLAModel(paper_model_config(random_init=True))
print("paper preset (meta device):")
per_component(paper)
