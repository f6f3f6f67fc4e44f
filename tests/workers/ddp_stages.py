"""Run under ``torchrun --nproc_per_node 2``: all three stages of the tiny policy under strict
DistributedDataParallel (gloo, ``find_unused_parameters=False``: any trainable parameter without a
gradient in a step is an error), then check that every rank holds identical parameters.

    torchrun --nproc_per_node 2 tests/workers/ddp_stages.py <dataset_root> <result.json>
"""

import json
import sys

import torch
import torch.distributed as dist
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.policies.factory import make_policy, make_pre_post_processors
from torch.nn.parallel import DistributedDataParallel

import lerobot_policy_gstvla  # noqa: F401
from lerobot_gstvla.policy.configuration_gstvla import GSTVLAConfig

STEPS_PER_STAGE = 3


def main(root: str, out: str) -> None:
    dist.init_process_group("gloo")
    rank, world = dist.get_rank(), dist.get_world_size()
    torch.manual_seed(0)  # same initial weights on every rank (DDP also broadcasts rank 0's)
    ds = LeRobotDataset(
        "local/synthetic_rgbd",
        root=root,
        depth_output_unit="m",
        delta_timestamps={"action": [i / 10 for i in range(10)]},
    )
    cfg = GSTVLAConfig.tiny(stage=1, device="cpu", push_to_hub=False)
    policy = make_policy(cfg, ds_meta=ds.meta)
    pre, _ = make_pre_post_processors(cfg, dataset_stats=ds.meta.stats)
    # each rank reads its own frames, as a distributed sampler would
    loader = torch.utils.data.DataLoader(
        torch.utils.data.Subset(ds, range(rank, len(ds), world)), batch_size=2
    )
    report = {"world": world, "stages": {}}
    for stage in (1, 2, 3):
        policy.config.stage = stage
        policy.apply_stage()
        ddp = DistributedDataParallel(policy, find_unused_parameters=False)
        opt = torch.optim.AdamW(policy.get_optim_params())
        batches = iter(loader)
        for _ in range(STEPS_PER_STAGE):
            loss, terms = ddp(pre(next(batches)))
            opt.zero_grad()
            loss.backward()
            opt.step()
        flat = torch.cat([p.detach().flatten() for p in policy.parameters()])
        gathered = [torch.empty_like(flat) for _ in range(world)]
        dist.all_gather(gathered, flat)
        report["stages"][stage] = {
            "max_abs_diff_between_ranks": max((g - gathered[0]).abs().max().item() for g in gathered),
            "trainable": sum(p.numel() for p in policy.parameters() if p.requires_grad),
            "cot_loss": terms["cot_loss"],
        }
    if rank == 0:
        with open(out, "w") as f:
            json.dump(report, f)
    dist.destroy_process_group()


if __name__ == "__main__":
    main(*sys.argv[1:3])
