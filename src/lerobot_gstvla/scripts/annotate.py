"""``gstvla-annotate``: write DA-CoT targets (and, where missing, metric depth and K) into a LeRobotDataset.

    gstvla-annotate --dataset.repo_id=local/fetch --dataset.root=DIR --output_root=DIR2 \\
        [--locator=segmentation|detector|state] [--detector.name=google/owlv2-base-patch16-ensemble] \\
        [--depth.name=depth-anything/Depth-Anything-V2-Metric-Indoor-Large-hf] [--camera=front] \\
        [--reference_camera=front] \\
        [--intrinsics.fovy=43.3 | --intrinsics.matrix='[[fx,0,cx],[0,fy,cy],[0,0,1]]'] [--in_place=true]

Every frame of the output holds the input's features plus ``observation.dacot`` (33,) float32 and
``observation.dacot_valid`` (33,) bool (layout: ``dacot/schema.py``), and, when the input lacks them,
``observation.images.<camera>_depth`` (a depth-map image feature in metres, from the frozen depth expert) and
``observation.intrinsics.<camera>`` (3, 3). The output is built in ``.<name>.partial`` next to the output
root and renamed at the end, so the input is never touched and a killed run leaves no half dataset;
rerunning the same command resumes from the last finished episode. ``--in_place=true`` writes over the
input root and keeps the original as ``<root>.bak``.
"""

import json
import logging
import os
import shutil
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
from lerobot.configs import parser
from tqdm import tqdm

from lerobot_gstvla.dacot.schema import DACOT_DIM, FIELDS, THOUGHTS, in_frame
from lerobot_gstvla.data.annotation.annotator import AnnotatorConfig, annotate_episode
from lerobot_gstvla.data.annotation.episodes import EpisodeBuilder, EpisodeSourceConfig, pose_key
from lerobot_gstvla.data.annotation.state import StateAnnotatorConfig, annotate_state_episode
from lerobot_gstvla.data.writer import COMMIT_EVERY, EpisodeWriter, carried_info, frame_from_item
from lerobot_gstvla.keys import (
    INFO_INTRINSICS,
    OBS_DACOT,
    OBS_DACOT_VALID,
    CameraKeys,
)
from lerobot_gstvla.scripts.cli_args import LocalDatasetArg
from lerobot_gstvla.scripts.interrupt import StopRequest

PROGRESS_FILE = "meta/gstvla_annotate.json"
DEFAULT_FEATURES = ("timestamp", "frame_index", "episode_index", "index", "task_index")
THOUGHT_COLUMNS = {
    th: np.concatenate([np.arange(f.start, f.start + f.size) for f in FIELDS if f.thought == th])
    for th in THOUGHTS
}  # entries of the DA-CoT vector per thought


@dataclass
class AnnotateConfig(EpisodeSourceConfig):
    """The input and output datasets; the episode settings (camera, locator, depth, K, trajectory keys)
    are those of :class:`lerobot_gstvla.data.annotation.episodes.EpisodeSourceConfig`."""

    dataset: LocalDatasetArg = field(default_factory=LocalDatasetArg)
    output_root: str | None = None  # new dataset directory (must not exist); required unless in_place
    output_repo_id: str | None = None  # id written into the output; None = the input's
    in_place: bool = False  # replace the input root, keeping it as <root>.bak
    annotator: AnnotatorConfig = field(default_factory=AnnotatorConfig)
    state: StateAnnotatorConfig = field(default_factory=StateAnnotatorConfig)  # --locator=state's thresholds
    commit_every: int = COMMIT_EVERY  # episodes per durable commit: a kill loses at most the ones in memory


# ---- what the output holds ----------------------------------------------------------------------------


def output_features(meta, cfg: AnnotateConfig) -> tuple[dict, bool, bool]:
    """Feature spec of the output, and whether depth / K are added for the camera."""
    cam = cfg.camera
    keys = CameraKeys(cam)
    depth_key, k_key, image_key = keys.depth, keys.intrinsics, keys.image
    if image_key not in meta.features:
        raise KeyError(f"--camera={cam}: {image_key} is not in the dataset; cameras: {meta.camera_keys}")
    ref = cfg.reference_camera or cam
    if ref != cam:
        if CameraKeys(ref).image not in meta.features:
            raise KeyError(
                f"--reference_camera={ref}: {CameraKeys(ref).image} is not in the dataset; cameras: "
                f"{meta.camera_keys}"
            )
        pose_key(meta, ref), pose_key(meta, cam)  # both poses, before anything is written
    feats = {}
    for name, ft in meta.features.items():
        if name in DEFAULT_FEATURES or name in (OBS_DACOT, OBS_DACOT_VALID):
            continue
        spec = {"dtype": ft["dtype"], "shape": tuple(ft["shape"]), "names": ft.get("names")}
        info = carried_info(ft)
        if info:
            spec["info"] = info
        feats[keys.depth if name == keys.depth_tensor else name] = spec  # the output takes LeRobot's key
    h, w = (
        feats[image_key]["shape"][:2] if feats[image_key]["shape"][-1] == 3 else feats[image_key]["shape"][1:]
    )
    add_depth = depth_key not in feats
    if add_depth and not cfg.depth.name:
        raise ValueError(
            f"the dataset has no {depth_key}: give a metric depth model with --depth.name=<Hub id or "
            "folder> (e.g. depth-anything/Depth-Anything-V2-Metric-Indoor-Large-hf)"
        )
    if not add_depth and cfg.depth.name:
        raise ValueError(f"the dataset already has {depth_key}; drop --depth.name={cfg.depth.name}")
    if add_depth:
        feats[depth_key] = {
            "dtype": "image",
            "shape": (h, w, 1),
            "names": ["height", "width", "channels"],
            "info": {"is_depth_map": True},
        }
    attached = INFO_INTRINSICS in (feats[image_key].get("info") or {})
    add_k = k_key not in feats and not attached
    given = cfg.intrinsics.fovy is not None or cfg.intrinsics.matrix is not None
    if add_k and not given:
        raise ValueError(
            f"the dataset has no {k_key} and no {INFO_INTRINSICS} in the info of {image_key}: attach K with "
            f"gstvla-intrinsics --dataset.root=<dir> --camera={cam} ..., or give --intrinsics.fovy=<deg> or "
            "--intrinsics.matrix='[[fx,0,cx],[0,fy,cy],[0,0,1]]' (pixels of the stored image)"
        )
    if not add_k and given:
        where = k_key if k_key in feats else f"{INFO_INTRINSICS} in the info of {image_key}"
        raise ValueError(f"the dataset already has K ({where}); drop --intrinsics.*")
    if add_k:
        feats[k_key] = {"dtype": "float32", "shape": (3, 3), "names": None}
    # the camera whose frame the DA-CoT is in (the policy's reference camera)
    feats[OBS_DACOT] = {"dtype": "float32", "shape": (DACOT_DIM,), "names": None, "info": {"frame": ref}}
    feats[OBS_DACOT_VALID] = {"dtype": "bool", "shape": (DACOT_DIM,), "names": None}
    return feats, add_depth, add_k


# ---- the run ----------------------------------------------------------------------------------------------


def _settings(cfg: AnnotateConfig) -> dict:
    s = asdict(cfg)
    s.pop("in_place")
    s.pop("commit_every")  # how often the output is made durable, not what it holds
    return s


def _paths(cfg: AnnotateConfig, input_root: Path) -> tuple[Path, Path, Path | None]:
    """(output root, partial build dir, backup dir or None)."""
    if cfg.in_place:
        if cfg.output_root:
            raise ValueError("--in_place=true writes over --dataset.root; drop --output_root")
        out = input_root
    elif not cfg.output_root:
        raise ValueError(
            "give --output_root=<new dir> (or --in_place=true to replace the input, keeping a backup)"
        )
    else:
        out = Path(cfg.output_root).resolve()
        if out == input_root:
            raise ValueError("--output_root equals --dataset.root; use --in_place=true to annotate in place")
    partial = out.parent / f".{out.name}.partial"
    backup = out.with_name(out.name + ".bak") if cfg.in_place else None
    return out, partial, backup


def _open_partial(cfg: AnnotateConfig, partial: Path, feats: dict, meta, repo_id: str) -> EpisodeWriter:
    """Create the partial output or resume it; its writer's entries are the annotated source episodes."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    def create(root: Path):
        use_videos = any(f["dtype"] == "video" for f in feats.values())
        return LeRobotDataset.create(
            repo_id, meta.fps, feats, root=root, robot_type=meta.robot_type, use_videos=use_videos
        )

    def open_writer(extra: dict | None = None) -> EpisodeWriter:
        settings = _settings(cfg)
        return EpisodeWriter.open(
            partial, repo_id, PROGRESS_FILE, settings, create, "gstvla-annotate", extra, cfg.commit_every
        )

    if (partial / "meta").exists():
        try:
            return open_writer()
        except ValueError:
            raise  # other settings: the user decides
        except Exception as err:  # noqa: BLE001  (a hard kill mid-write: the partial build cannot be trusted)
            logging.warning("the partial build %s cannot be resumed (%s); starting over", partial, err)
    if partial.exists():
        shutil.rmtree(partial)
    return open_writer({"complete": False})


def _finish(partial: Path, out: Path, backup: Path | None) -> None:
    if backup is not None and out.exists():
        os.rename(out, backup)
    os.rename(partial, out)


def check_input(root: Path, repo_id: str, given_root: bool) -> None:
    """Before anything is created: the input must be a local LeRobot dataset, of the id given when its
    recorder wrote one down. gstvla-annotate never downloads (download with ``hf download --repo-type
    dataset <id> --local-dir <dir>`` first)."""
    where = f"--dataset.root={root}" if given_root else f"{root} (HF_LEROBOT_HOME/--dataset.repo_id)"
    if not (root / "meta" / "info.json").is_file():
        what = "does not exist" if not root.exists() else "is not a LeRobot dataset (no meta/info.json)"
        raise FileNotFoundError(
            f"{where} {what}; give the root of a local dataset (gstvla-annotate does not "
            f"download: fetch a Hub dataset first, e.g. hf download --repo-type dataset "
            f"{repo_id} --local-dir DIR)"
        )
    record = root / "meta" / "gstvla_record.json"
    if record.is_file():
        recorded = json.loads(record.read_text()).get("repo_id")
        if recorded is not None and recorded != repo_id:
            raise ValueError(
                f"--dataset.repo_id={repo_id} but {root} was recorded as {recorded}; pass "
                f"--dataset.repo_id={recorded} (the output is stamped with it)"
            )


@parser.wrap()
def annotate(cfg: AnnotateConfig) -> Path:
    """Annotate every episode; returns the output root."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.utils.constants import HF_LEROBOT_HOME

    input_root = (
        Path(cfg.dataset.root).resolve() if cfg.dataset.root else HF_LEROBOT_HOME / cfg.dataset.repo_id
    )
    check_input(input_root, cfg.dataset.repo_id, given_root=cfg.dataset.root is not None)
    out, partial, backup = _paths(cfg, input_root)
    progress_path = partial / PROGRESS_FILE
    if progress_path.exists() and json.loads(progress_path.read_text()).get("complete"):
        _finish(partial, out, backup)  # killed between the renames of a finished run
        logging.info("finished the rename of a completed run into %s", out)
        return out
    if backup is not None and backup.exists():
        raise FileExistsError(f"{backup} exists: move it away before annotating {input_root} in place")
    if not cfg.in_place and out.exists():
        raise FileExistsError(f"--output_root={out} exists; choose a new directory")
    src = LeRobotDataset(cfg.dataset.repo_id, root=input_root, depth_output_unit="m")
    feats, add_depth, add_k = output_features(src.meta, cfg)
    keys = CameraKeys(cfg.camera)
    legacy = keys.depth_tensor
    builder = EpisodeBuilder(cfg, src.meta, add_depth, add_k)
    repo_id = cfg.output_repo_id or cfg.dataset.repo_id
    writer = _open_partial(cfg, partial, feats, src.meta, repo_id)
    lengths = [int(n) for n in src.meta.episodes["length"]]
    starts = np.concatenate([[0], np.cumsum(lengths)])
    done = len(writer.episodes)
    bar = tqdm(total=int(starts[-1]), initial=int(starts[done]), desc="gstvla-annotate", unit="frame")
    counts = dict.fromkeys(THOUGHTS, 0)
    per_task: dict[str, dict[str, int]] = {}  # task -> frames and frames with each thought valid
    timing = {"read": 0.0, "depth": 0.0, "locate": 0.0, "annotate": 0.0, "write": 0.0}
    builder.tick = lambda stage: bar.set_postfix_str(f"episode {ep}: {stage}")
    n_frames, stopped = 0, False
    with StopRequest() as stop:
        try:
            for ep in range(done, len(lengths)):
                if stop.requested:
                    stopped = True
                    break
                t0 = time.perf_counter()
                frames = [src[int(i)] for i in range(starts[ep], starts[ep + 1])]
                for f in frames:  # a dataset of GST-VLA's former depth key: written with LeRobot's
                    if legacy in f:
                        f[keys.depth] = f.pop(legacy)
                t1 = time.perf_counter()
                builder.add_depth_and_k(frames)
                t2 = time.perf_counter()
                if cfg.locator == "state":
                    episode = builder.state_episode(frames)
                    t3 = time.perf_counter()
                    result = annotate_state_episode(episode, cfg.state)
                else:
                    episode = builder.episode(frames)
                    t3 = time.perf_counter()
                    result = annotate_episode(episode, cfg.annotator)
                moved = builder.reference_from_camera(frames)
                if moved is not None:  # into the reference camera's frame
                    result.vector = in_frame(result.vector, moved).astype(np.float32)
                t4 = time.perf_counter()
                for f, vec, ok in zip(frames, result.vector, result.valid, strict=True):
                    f[OBS_DACOT], f[OBS_DACOT_VALID] = torch.from_numpy(vec), torch.from_numpy(ok)
                writer.write_episode([frame_from_item(f, feats) for f in frames], ep)
                task = frames[0]["task"]
                per_task.setdefault(task, dict.fromkeys(["frames", *THOUGHTS], 0))["frames"] += len(frames)
                for th, cols in THOUGHT_COLUMNS.items():
                    counts[th] += int(result.valid[:, cols].all(1).sum())
                    per_task[task][th] += int(result.valid[:, cols].all(1).sum())
                for k, dt in zip(
                    timing, (t1 - t0, t2 - t1, t3 - t2, t4 - t3, time.perf_counter() - t4), strict=True
                ):
                    timing[k] += dt
                n_frames += len(frames)
                bar.update(len(frames))
                bar.set_postfix(s_per_frame=f"{sum(timing.values()) / n_frames:.3f}")
        finally:
            bar.close()
            writer.close()
    if n_frames:
        per = {k: v / n_frames for k, v in timing.items()}
        parts = ", ".join(f"{k} {v:.3f}" for k, v in per.items())
        print(
            f"gstvla-annotate: {n_frames} frames, {sum(per.values()):.3f} s/frame ({parts}); frames with each "
            f"thought valid: " + ", ".join(f"{k} {v}/{n_frames}" for k, v in counts.items()),
            flush=True,
        )
        if len(per_task) > 1:
            print("frames with each thought valid, per task:", flush=True)
            for task, c in per_task.items():
                cells = ", ".join(f"{th} {100 * c[th] / c['frames']:.0f}%" for th in THOUGHTS)
                print(f"  {task} ({c['frames']} frames): {cells}", flush=True)
        for thought in ("c1", "c2", "c3", "c4"):
            if counts[thought] == 0:
                logging.warning("no frame got a valid %s in this run", thought)
    if stopped:
        logging.warning(
            "stopped by signal after %d/%d episodes; %s is untouched; rerun the same command to resume",
            len(writer.episodes),
            len(lengths),
            input_root,
        )
        raise SystemExit(130)
    writer.progress["complete"] = True
    writer.save_progress()
    _finish(partial, out, backup)
    logging.info("annotated dataset written to %s%s", out, f" (original kept in {backup})" if backup else "")
    return out


def main():
    from lerobot.utils.utils import init_logging

    init_logging()
    annotate()


if __name__ == "__main__":
    sys.exit(main())
