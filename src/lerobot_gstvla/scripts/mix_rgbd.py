"""``gstvla-mix-rgbd``: the stage-1 dataset, a robot dataset plus depth-only RGB-D scene frames.

    gstvla-mix-rgbd --robot.repo_id=local/fetch --robot.root=DIR --scenes.repo_id=local/scenes \\
        --scenes.root=DIR2 --dataset.repo_id=local/stage1 --dataset.root=DIR3 [--scene_fraction=0.5]

Every robot frame (RGB, depth, K, state, action of ``--camera``) and as many scene frames as make
``--scene_fraction`` of the output (cycling through the scenes when it holds fewer). A scene frame's
state and action are NaN and its ``frame.action_is_pad`` is true: in training it gives L_depth only.
Train stage 1 on it with ``lerobot-train --dataset.root=DIR3 --policy.stage=1 ...``; stages 2 and 3 read
the robot dataset. How and why: :mod:`lerobot_gstvla.data.rgbd`.
"""

from dataclasses import dataclass, field
from pathlib import Path

from lerobot.configs import parser

from lerobot_gstvla.scripts.cli_args import LocalDatasetArg


@dataclass
class MixRGBDConfig:
    robot: LocalDatasetArg = field(default_factory=LocalDatasetArg)
    scenes: LocalDatasetArg = field(default_factory=lambda: LocalDatasetArg(repo_id="local/rgbd_scenes"))
    dataset: LocalDatasetArg = field(default_factory=lambda: LocalDatasetArg(repo_id="local/gstvla_stage1"))
    scene_fraction: float = 0.5  # share of the output's frames that are scenes, in [0, 1)
    camera: str = "front"

    def validate(self) -> None:
        if self.dataset.root is None:
            raise ValueError("give the output directory: --dataset.root=DIR")
        if not 0.0 <= self.scene_fraction < 1.0:
            raise ValueError(f"--scene_fraction={self.scene_fraction} must be in [0, 1)")


def mix(cfg: MixRGBDConfig) -> Path:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_gstvla.data.rgbd import mix_robot_and_scenes

    cfg.validate()
    robot = LeRobotDataset(cfg.robot.repo_id, root=cfg.robot.root, depth_output_unit="m")
    scenes = LeRobotDataset(cfg.scenes.repo_id, root=cfg.scenes.root, depth_output_unit="m")
    root, n_robot, n_scene = mix_robot_and_scenes(
        robot, scenes, cfg.camera, cfg.scene_fraction, Path(cfg.dataset.root), cfg.dataset.repo_id
    )
    print(
        f"wrote {n_robot} robot + {n_scene} scene frames ({n_scene / (n_robot + n_scene):.0%} scenes) to {root}"
    )
    return root


@parser.wrap()
def main_config(cfg: MixRGBDConfig):
    return mix(cfg)


def main():
    from lerobot.utils.utils import init_logging

    init_logging()
    main_config()


if __name__ == "__main__":
    main()
