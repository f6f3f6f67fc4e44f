"""Train GST-VLA for a few steps with a plain PyTorch loop over a LeRobotDataset, then save a checkpoint
that ``GSTVLAPolicy.from_pretrained``, ``lerobot-eval --policy.path`` and ``gstvla-visualize`` load.

    python examples/03_train.py [--steps 20] [--stage 1] [--output_dir /tmp/gstvla_example_ckpt]

The same run with LeRobot's trainer: ``lerobot-train --policy.type=gstvla --dataset.repo_id=... `` with
the files of policies_config/. Each stage is its own run (docs/design.md, Stages): the next one starts from this
checkpoint with ``--policy.path=<ckpt> --policy.stage=N``.
"""

import argparse
import time

import torch
from example_data import REPO_ID, make_dataset
from lerobot.datasets.factory import resolve_delta_timestamps
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.policies.factory import make_policy, make_pre_post_processors

import lerobot_policy_gstvla  # noqa: F401  (registers the plugin)
from lerobot_gstvla.policy.configuration_gstvla import GSTVLAConfig

parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
parser.add_argument("--root", default="/tmp/gstvla_example_data", help="where the example dataset is written")
parser.add_argument("--output_dir", default="/tmp/gstvla_example_ckpt", help="checkpoint directory")
parser.add_argument("--steps", type=int, default=20)
parser.add_argument("--stage", type=int, default=2, choices=(1, 2, 3), help="1: flow + depth; 2-3: + DA-CoT")
parser.add_argument("--batch_size", type=int, default=4)
args = parser.parse_args()

torch.manual_seed(0)
config = GSTVLAConfig.tiny(device="cpu", push_to_hub=False, stage=args.stage)
meta = make_dataset(args.root).meta
# Action chunks: LeRobot reads `chunk_size` future actions per frame from the config's delta indices.
dataset = LeRobotDataset(
    REPO_ID, root=args.root, depth_output_unit="m", delta_timestamps=resolve_delta_timestamps(config, meta)
)
policy = make_policy(config, ds_meta=meta).train()  # the stage's parts trainable, the rest frozen
preprocess, postprocess = make_pre_post_processors(config, dataset_stats=meta.stats)
optimizer = torch.optim.AdamW(policy.get_optim_params(), weight_decay=config.weight_decay)
loader = torch.utils.data.DataLoader(dataset, batch_size=args.batch_size, shuffle=True, drop_last=True)

step, start = 0, time.perf_counter()
while step < args.steps:
    for raw in loader:
        loss, terms = policy.forward(preprocess(raw))
        optimizer.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(policy.parameters(), config.grad_clip_norm)
        optimizer.step()
        step += 1
        if step == 1 or step % 5 == 0 or step == args.steps:
            print(f"step {step:3d}  " + "  ".join(f"{k} {v:.4f}" for k, v in terms.items()))
        if step == args.steps:
            break
print(f"{args.steps} steps in {time.perf_counter() - start:.1f} s")

for part in (policy, preprocess, postprocess):  # config.json, model.safetensors, policy_*processor*.json
    part.save_pretrained(args.output_dir)
print(f"checkpoint: {args.output_dir}")
