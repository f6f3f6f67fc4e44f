"""``gstvla-render-scenes``: depth-only RGB-D table-top scenes rendered by MuJoCo, in the ScanNet layout.

    gstvla-render-scenes --out=outputs/scenes_raw [--scenes=32] [--frames=8] [--size=128] [--seed=0]

Writes ``<out>/scene<seed>_00/{color,depth,intrinsic,pose}/`` per scene (JPEG colour, 16-bit depth in
millimetres, 4 x 4 K, camera-to-world poses), the offline stand-in for ScanNet-style RGB-D data that
``gstvla-convert-rgbd --layout=scannet`` reads. Scenes: :mod:`lerobot_gstvla.envs.scenes`.
"""

from dataclasses import dataclass
from pathlib import Path

from lerobot.configs import parser
from tqdm import tqdm


@dataclass
class RenderScenesConfig:
    out: str = "outputs/scenes_raw"
    scenes: int = 32  # scenes, each with random objects, table, lighting
    frames: int = 8  # camera poses per scene
    size: int = 128  # square image side in pixels
    fovy: float = 45.0  # vertical field of view, degrees
    seed: int = 0  # scene i uses seed + i

    def validate(self) -> None:
        if min(self.scenes, self.frames, self.size) < 1:
            raise ValueError("--scenes, --frames and --size must be >= 1")
        out = Path(self.out)
        if out.exists() and any(out.iterdir()):
            raise FileExistsError(f"{out} is not empty; choose a new --out")


def render_scenes(cfg: RenderScenesConfig) -> Path:
    from lerobot_gstvla.data.rgbd import write_scannet_sequence
    from lerobot_gstvla.envs.scenes import render_scene

    cfg.validate()
    out = Path(cfg.out)
    for i in tqdm(range(cfg.scenes), desc="gstvla-render-scenes", unit="scene"):
        seed = cfg.seed + i
        frames = render_scene(seed, cfg.frames, cfg.size, cfg.size, cfg.fovy)
        write_scannet_sequence(out, f"scene{seed:04d}_00", frames)
    print(f"wrote {cfg.scenes} scenes x {cfg.frames} frames ({cfg.size} px) to {out}")
    return out


@parser.wrap()
def main_config(cfg: RenderScenesConfig):
    return render_scenes(cfg)


def main():
    from lerobot.utils.utils import init_logging

    init_logging()
    main_config()


if __name__ == "__main__":
    main()
