"""A small RGB-D LeRobotDataset made on the fly: a table plane with a coloured box seen by a pinhole
camera, consistent depth and intrinsics, a state, actions that move towards the box, and DA-CoT
targets whose c1 is the box centre. Used by the integration tests (no simulator needed)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from lerobot_gstvla.dacot.schema import DACOT_DIM, DaCoT

FPS = 10
SIZE = 64
STATE_DIM, ACTION_DIM = 8, 4  # as the gstvla_fetch env, so policies trained here can be evaluated there
K = np.array([[80.0, 0, SIZE / 2], [0, 80.0, SIZE / 2], [0, 0, 1]], dtype=np.float32)
TASKS = ("pick up the red cube", "push the blue block to the left")
REPO_ID = "local/synthetic_rgbd"


def features(with_dacot: bool = True) -> dict:
    f = {
        "observation.images.front": {
            "dtype": "image",
            "shape": (SIZE, SIZE, 3),
            "names": ["height", "width", "channels"],
        },
        "observation.images.front_depth": {
            "dtype": "image",
            "shape": (SIZE, SIZE, 1),
            "names": ["height", "width", "channels"],
            "info": {"is_depth_map": True},
        },
        "observation.intrinsics.front": {"dtype": "float32", "shape": (3, 3), "names": None},
        "observation.state": {"dtype": "float32", "shape": (STATE_DIM,), "names": None},
        "action": {"dtype": "float32", "shape": (ACTION_DIM,), "names": None},
    }
    if with_dacot:
        f["observation.dacot"] = {"dtype": "float32", "shape": (DACOT_DIM,), "names": None}
        f["observation.dacot_valid"] = {"dtype": "bool", "shape": (DACOT_DIM,), "names": None}
    return f


def frame(rng: np.random.Generator, episode: int, t: int, with_dacot: bool = True) -> dict:
    """One frame: plane at 0.8 m, a box whose centre pixel drifts with the episode and time."""
    u0, v0 = 20 + 3 * episode + t // 3, 26 + 2 * episode
    depth = np.full((SIZE, SIZE, 1), 0.8, dtype=np.float32)
    depth[v0 - 5 : v0 + 5, u0 - 5 : u0 + 5] = 0.72
    depth[:2] = 0.0  # an invalid band, as at a sensor's border
    rgb = np.full((SIZE, SIZE, 3), 90, dtype=np.uint8)
    rgb[v0 - 5 : v0 + 5, u0 - 5 : u0 + 5] = (200, 30, 30) if episode % 2 == 0 else (30, 30, 200)
    centre = np.linalg.inv(K) @ np.array([u0, v0, 1.0]) * 0.72
    state = np.concatenate([centre + 0.01 * t, [0.0, 0.0, 0.0, 0.04, 0.0]]).astype(np.float32)
    action = np.array([0.1 * np.cos(t), 0.1 * np.sin(t), -0.05, 1.0 if t < 6 else -1.0], dtype=np.float32)
    out = {
        "observation.images.front": rgb,
        "observation.images.front_depth": depth,
        "observation.intrinsics.front": K.copy(),
        "observation.state": state,
        "action": action + rng.normal(0, 0.01, ACTION_DIM).astype(np.float32),
        "task": TASKS[episode % 2],
    }
    if with_dacot:
        rec = DaCoT(
            centroid=tuple(centre.tolist()),
            contact_offset=(0.0, -0.025, 0.0),
            approach_normal=(0.0, -1.0, 0.0),
        )
        vec, valid = rec.to_vector()
        out["observation.dacot"], out["observation.dacot_valid"] = vec.astype(np.float32), valid
    return out


def make_dataset(
    root: Path,
    episodes: int = 2,
    frames: int = 12,
    with_dacot: bool = True,
    repo_id: str = REPO_ID,
):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset.create(
        repo_id=repo_id,
        fps=FPS,
        features=features(with_dacot),
        root=root,
        robot_type="synthetic",
        use_videos=False,
    )
    rng = np.random.default_rng(0)
    for e in range(episodes):
        for t in range(frames):
            ds.add_frame(frame(rng, e, t, with_dacot))
        ds.save_episode()
    ds.finalize()
    return ds


def synthetic_dataset(root: Path, episodes: int = 2, frames: int = 12, chunk: int = 10):
    """make_dataset, read back as training reads it: metres, ``chunk``-step action targets."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    make_dataset(root, episodes=episodes, frames=frames)
    return LeRobotDataset(
        REPO_ID,
        root=root,
        depth_output_unit="m",
        delta_timestamps={"action": [i / FPS for i in range(chunk)]},
    )


def save_untrained_checkpoint(cfg, ds, out: Path) -> Path:
    """A checkpoint folder of ``cfg``'s policy with seeded untrained weights and its processors fitted to
    ``ds`` (statistics; one training batch sets the reference depth), as lerobot-train writes one."""
    import torch
    from lerobot.policies.factory import make_policy, make_pre_post_processors

    torch.manual_seed(0)
    policy = make_policy(cfg, ds_meta=ds.meta)
    pre, post = make_pre_post_processors(cfg, dataset_stats=ds.meta.stats)
    pre(next(iter(torch.utils.data.DataLoader(ds, batch_size=2))))
    for part in (policy, pre, post):
        part.save_pretrained(out)
    return out
