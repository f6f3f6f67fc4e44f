"""Draw what the policy perceives for one frame: the Gaussian field projected into the image and in 3D,
the pooling queries' attention over the patches, and the DA-CoT with c1 and the waypoints.

    python examples/04_draw_field.py [--policy_path /tmp/gstvla_example_ckpt] [--out /tmp/gstvla_field.png]

Without --policy_path the tiny policy is untrained (random GST); the command-line tool does the same
from a checkpoint: ``gstvla-visualize --policy.path=<ckpt> --dataset.repo_id=... --dataset.root=...``.
"""

import argparse

import torch
from example_data import make_dataset
from lerobot.policies.factory import make_policy, make_pre_post_processors
from lerobot.processor import PolicyProcessorPipeline

import lerobot_policy_gstvla  # noqa: F401  (registers the plugin)
from lerobot_gstvla.analysis.figures import capture, save_field_figure, single_frame_batch
from lerobot_gstvla.dacot.schema import DaCoT
from lerobot_gstvla.policy.configuration_gstvla import GSTVLAConfig
from lerobot_gstvla.policy.modeling_gstvla import GSTVLAPolicy

parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
parser.add_argument("--root", default="/tmp/gstvla_example_data", help="where the example dataset is written")
parser.add_argument(
    "--policy_path", default=None, help="a checkpoint (e.g. from 03_train.py); default: untrained"
)
parser.add_argument("--frame", type=int, default=3)
parser.add_argument("--out", default="/tmp/gstvla_field.png")
args = parser.parse_args()

dataset = make_dataset(args.root)
if args.policy_path:
    policy = GSTVLAPolicy.from_pretrained(args.policy_path)
    preprocess = PolicyProcessorPipeline.from_pretrained(
        args.policy_path, config_filename="policy_preprocessor.json"
    )
else:
    torch.manual_seed(0)
    config = GSTVLAConfig.tiny(device="cpu", push_to_hub=False, stage=2)
    policy = make_policy(config, ds_meta=dataset.meta)
    preprocess, _ = make_pre_post_processors(config, dataset_stats=dataset.meta.stats)
policy.eval()

frame = dataset[args.frame]
view = capture(
    policy,
    preprocess(single_frame_batch(frame)),
    image=frame["observation.images.front"].permute(1, 2, 0).numpy(),  # (H, W, 3) as stored
    ee_position=frame["observation.state"][:3].numpy(),  # raw state: the end effector, camera frame
    target=DaCoT.from_vector(frame["observation.dacot"].numpy(), frame["observation.dacot_valid"].numpy()),
)
print(
    f"{int(view.valid.sum())} valid Gaussians on a {view.grid[0]}x{view.grid[1]} patch grid; "
    f"median std {torch.tensor(view.log_scales).exp().median():.3f} m; mean opacity {view.opacities.mean():.2f}"
)
print(f"wrote {save_field_figure(view, args.out)}")
