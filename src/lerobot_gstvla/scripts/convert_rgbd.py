"""``gstvla-convert-rgbd``: an RGB-D folder (ScanNet, NYU-style or Hypersim PNG exports) -> a LeRobotDataset.

    gstvla-convert-rgbd --input=DIR --layout=scannet|paired --dataset.repo_id=local/scenes \\
        --dataset.root=DIR2 [--depth_scale=1000] [--depth_kind=z|ray] [--image_size=128] [--camera=front]

One episode per sequence; every frame holds ``observation.images.<camera>`` (RGB),
``observation.images.<camera>_depth`` (z-depth in metres, 0 = invalid) and ``observation.intrinsics.<camera>``
(K of the stored image), with an empty task and no state or action. ``--image_size`` centre-crops to a
square and resizes (K follows), as a robot dataset to mix with needs (``gstvla-mix-rgbd``). The layouts
and their files: :mod:`lerobot_gstvla.data.rgbd`. A missing or unreadable file is an error naming it.
"""

from dataclasses import dataclass, field
from pathlib import Path

from lerobot.configs import parser
from tqdm import tqdm

from lerobot_gstvla.scripts.cli_args import LocalDatasetArg


@dataclass
class ConvertRGBDConfig:
    input: str = ""  # the RGB-D folder
    layout: str = "scannet"  # scannet | paired (lerobot_gstvla.data.rgbd.LAYOUTS)
    dataset: LocalDatasetArg = field(default_factory=lambda: LocalDatasetArg(repo_id="local/rgbd_scenes"))
    depth_scale: float = 1000.0  # stored depth units per metre (ScanNet, NYU exports: 1000; TUM: 5000)
    depth_kind: str = "z"  # z: z-depth; ray: distance from the camera centre (Hypersim)
    color_dir: str = "rgb"  # paired layout: colour sub-folder
    depth_dir: str = "depth"  # paired layout: depth sub-folder
    camera: str = "front"  # camera name of the output keys (the robot dataset's camera)
    image_size: int | None = None  # square output side; None keeps the depth image's size
    fps: int = 30  # frame rate written into the dataset (scene frames are not a trajectory)
    video: bool = False  # store RGB as video instead of PNG frames

    def validate(self) -> None:
        if not self.input:
            raise ValueError("give the RGB-D folder: --input=DIR")
        if self.depth_scale <= 0:
            raise ValueError(f"--depth_scale={self.depth_scale} must be > 0 (stored units per metre)")
        if self.dataset.root is None:
            raise ValueError("give the output directory: --dataset.root=DIR")


def convert(cfg: ConvertRGBDConfig) -> Path:
    from lerobot_gstvla.data.rgbd import (
        load_frame,
        read_layout,
        scene_frames,
        square_crop_resize,
        write_new_dataset,
    )
    from lerobot_gstvla.data.writer import camera_features

    cfg.validate()
    sequences = read_layout(Path(cfg.input), cfg.layout, cfg.color_dir, cfg.depth_dir)
    first = sequences[0].frames[0]
    rgb, _, _ = square_crop_resize(
        *load_frame(first, cfg.depth_scale, cfg.depth_kind), first.K, cfg.image_size
    )
    features = camera_features(cfg.camera, rgb.shape[0], rgb.shape[1], cfg.video)
    total = sum(len(s.frames) for s in sequences)
    bar = tqdm(total=total, desc="gstvla-convert-rgbd", unit="frame")

    def episodes():
        for seq in sequences:
            frames = list(scene_frames(seq, cfg.camera, cfg.depth_scale, cfg.depth_kind, cfg.image_size))
            shapes = {f[f"observation.images.{cfg.camera}"].shape for f in frames}
            if shapes != {rgb.shape}:
                raise ValueError(
                    f"sequence {seq.name}: images of {sorted(shapes)} after conversion, the first sequence "
                    f"gave {rgb.shape}; give --image_size to bring all to one square size"
                )
            bar.update(len(frames))
            yield frames

    try:
        root = write_new_dataset(
            Path(cfg.dataset.root), cfg.dataset.repo_id, cfg.fps, features, episodes(), cfg.video
        )
    finally:
        bar.close()
    print(
        f"converted {len(sequences)} sequences, {total} frames ({rgb.shape[1]} x {rgb.shape[0]}) into {root}"
    )
    return root


@parser.wrap()
def main_config(cfg: ConvertRGBDConfig):
    return convert(cfg)


def main():
    from lerobot.utils.utils import init_logging

    init_logging()
    main_config()


if __name__ == "__main__":
    main()
