"""``gstvla-visualize``: draw a checkpoint's Gaussian field, pooling attention and DA-CoT for one observation.

    gstvla-visualize --policy.path=<ckpt>/pretrained_model \\
        --dataset.repo_id=local/x --dataset.root=DIR --frame=0 --out=field.png
    MUJOCO_GL=egl gstvla-visualize --policy.path=<ckpt>/pretrained_model \\
        --env.type=gstvla_fetch --env.task=pick_place --seed=0 --out=field.png
    # the same: python -m lerobot_gstvla.scripts.visualize ...

The observation is a dataset frame (``--dataset.*``, ``--frame``: its global index) or the first
observation of a live env reset with ``--seed`` (``--env.*``). It goes through the checkpoint's own
preprocessor; the picture is drawn on the observation's image at its stored resolution. ``--rerun=true``
also writes ``<out>.rrd`` (needs the rerun SDK). See docs/visualize.md.
"""

import logging
from dataclasses import dataclass, field
from pathlib import Path

from lerobot.configs import parser
from lerobot.envs.configs import EnvConfig

import lerobot_policy_gstvla  # noqa: F401  (registers the policy config and the env types)
from lerobot_gstvla.keys import OBS_DACOT, OBS_DACOT_VALID, OBS_STATE, CameraKeys
from lerobot_gstvla.scripts.cli_args import CheckpointArg


@dataclass
class VisualizeDatasetConfig:
    repo_id: str | None = None  # dataset id; with root, a local LeRobotDataset
    root: str | None = None  # dataset directory; None = $HF_LEROBOT_HOME/<repo_id>
    video_backend: str | None = None  # e.g. pyav when torchcodec is unavailable; None = LeRobot's default


@dataclass
class VisualizeConfig(CheckpointArg):
    dataset: VisualizeDatasetConfig = field(default_factory=VisualizeDatasetConfig)
    env: EnvConfig | None = None  # --env.type=gstvla_fetch --env.task=... for a live observation
    frame: int = 0  # global frame index in the dataset
    seed: int = 0  # env reset seed
    out: str = "gstvla_field.png"  # PNG to write
    rerun: bool = False  # also write <out>.rrd with the rerun SDK
    ee_from_state: bool = True  # observation.state[:3] is the end effector in the camera frame (gstvla_fetch)
    queries: int = 4  # single pooling queries shown (the most focused ones)
    max_gaussians_3d: int = 200  # most opaque Gaussians drawn as 3D ellipsoids
    dpi: int = 100  # the PNG is 16 x 10 inches at this dpi
    device: str = "cpu"  # where the policy runs

    def validate(self) -> None:
        """Checked before anything slow runs (errors raised while draccus parses would be re-wrapped)."""
        self.require_checkpoint()
        if (self.env is None) == (self.dataset.repo_id is None):
            raise ValueError(
                "give exactly one source: --dataset.repo_id=... (with --dataset.root, --frame) "
                "or --env.type=gstvla_fetch (with --env.task, --seed)"
            )


def dataset_observation(cfg: VisualizeConfig, depth_unit: str) -> dict:
    """One raw frame of the dataset (channel-first tensors, depth in the policy's unit) and its task."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    kw = {"video_backend": cfg.dataset.video_backend} if cfg.dataset.video_backend else {}
    ds = LeRobotDataset(cfg.dataset.repo_id, root=cfg.dataset.root, depth_output_unit=depth_unit, **kw)
    if not 0 <= cfg.frame < len(ds):
        raise IndexError(f"--frame={cfg.frame} is outside the dataset's {len(ds)} frames")
    return dict(ds[cfg.frame])


def env_observation(cfg: VisualizeConfig) -> dict:
    """The first observation of ``cfg.env`` reset with ``cfg.seed``, in LeRobot's policy keys."""
    import torch
    from lerobot.envs import make_task_env, prepare_canonical_observation

    if "," in (cfg.env.task or ""):
        raise ValueError(f"--env.task={cfg.env.task!r} names several tasks; name one task to draw")
    vec = make_task_env(cfg.env, n_envs=1)
    try:
        obs, _ = vec.reset(seed=cfg.seed)  # batched: (1, ...) in LeRobot keys
        task = vec.call("task_description")[0]
    finally:
        vec.close()
    frame = {k: v[0] for k, v in prepare_canonical_observation(obs).items() if isinstance(v, torch.Tensor)}
    frame["task"] = task
    return frame


def main_config(cfg: VisualizeConfig) -> Path:
    from lerobot_gstvla.analysis.figures import capture, log_rerun, save_field_figure, single_frame_batch
    from lerobot_gstvla.dacot.schema import DaCoT
    from lerobot_gstvla.policy.modeling_gstvla import GSTVLAPolicy
    from lerobot_gstvla.policy.processor_gstvla import make_gstvla_pre_post_processors_from_pretrained

    cfg.validate()
    if cfg.rerun:  # fail before the slow part
        try:
            import rerun  # noqa: F401
        except ImportError as e:
            raise SystemExit(
                "--rerun=true needs the rerun SDK (pip install rerun-sdk); it is not installed"
            ) from e
    frame = env_observation(cfg) if cfg.env is not None else dataset_observation(cfg, cfg.policy.depth_unit)
    path = cfg.policy.pretrained_path
    policy = GSTVLAPolicy.from_pretrained(path, config=cfg.policy).to(cfg.device).eval()
    pre, _ = make_gstvla_pre_post_processors_from_pretrained(  # registered steps only (docs/reliability.md)
        policy.config, path, preprocessor_overrides={"device_processor": {"device": cfg.device}}
    )
    image_key = CameraKeys(policy.config.camera_name).image
    if image_key not in frame:
        raise KeyError(f"{image_key} (the policy's camera) is not in the observation; keys: {sorted(frame)}")
    ee = None
    if cfg.ee_from_state:
        state = frame[OBS_STATE]  # raw, not normalised
        if state.shape[-1] < 3:
            raise ValueError(
                f"--ee_from_state=true needs observation.state[:3]; the state has {state.shape[-1]} "
                "entries (set --ee_from_state=false)"
            )
        ee = state[:3].double().numpy()
    target = None
    if OBS_DACOT in frame:
        valid = frame.get(OBS_DACOT_VALID)
        target = DaCoT.from_vector(frame[OBS_DACOT].numpy(), None if valid is None else valid.numpy())
    batch = pre(single_frame_batch(frame))
    image = frame[image_key].permute(1, 2, 0).float().numpy()  # (H, W, 3) in [0, 1]
    view = capture(policy, batch, image, ee_position=ee, target=target)
    out = save_field_figure(
        view, cfg.out, n_queries=cfg.queries, max_gaussians_3d=cfg.max_gaussians_3d, dpi=cfg.dpi
    )
    logging.info("wrote %s", out)
    print(f"wrote {out}\nDA-CoT: {view.cot_text!r}")
    if cfg.rerun:
        print(f"wrote {log_rerun(view, Path(cfg.out).with_suffix('.rrd'))}")
    return out


@parser.wrap()
def visualize(cfg: VisualizeConfig) -> Path:
    return main_config(cfg)


def main():
    logging.basicConfig(level=logging.INFO)
    visualize()


if __name__ == "__main__":
    main()
