"""Resumable, episode-durable writing of a LeRobotDataset: the one protocol of ``gstvla-record`` and
``gstvla-annotate``.

A progress file inside the dataset (``meta/gstvla_<tool>.json``) holds the settings of the run, one
entry per saved episode (what it was made from: an env seed, a source episode index), the entry being
saved, and whatever else the tool keeps there. Writing an episode is: mark its entry pending, save the
episode, make it durable, record the entry as saved. A process killed at any point leaves a dataset
that loads with every episode saved before it, and :meth:`EpisodeWriter.open` resumes it: a pending
entry whose episode reached the disk counts as saved, and a run with other settings is refused.

Durability: LeRobot keeps the current data file's Parquet writer and a buffer of episode metadata open
until ``finalize()``, so a process killed after ``save_episode`` leaves a dataset that cannot be loaded.
:func:`commit_episode` finalizes after every episode and reopens the dataset with
``LeRobotDataset.resume``, which starts the next episode in a new data file. The cost is one data and
one metadata file per episode, and reopening rereads the metadata: measured on a 2-core CPU, 0.09 s
after the first episode growing to 0.34 s after the 40th (``save_episode`` itself takes 0.04 s), so a
recording of thousands of episodes should be split over several datasets until LeRobot can flush its
writers without closing the dataset.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from lerobot_gstvla.keys import CameraKeys


def commit_episode(ds, **resume_kwargs):
    """``ds.save_episode()``, then make it durable; returns the dataset to keep writing to."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds.save_episode()
    ds.finalize()
    return LeRobotDataset.resume(ds.repo_id, root=Path(ds.root), **resume_kwargs)


def camera_features(camera: str, height: int, width: int, video: bool) -> dict:
    """LeRobot features of one RGB-D camera: RGB, z-depth in metres (a lossless depth-map image) and K."""
    keys = CameraKeys(camera)
    return {
        keys.image: {
            "dtype": "video" if video else "image",
            "shape": (height, width, 3),
            "names": ["height", "width", "channels"],
        },
        keys.depth: {
            "dtype": "image",
            "shape": (height, width, 1),
            "names": ["height", "width", "channels"],
            "info": {"is_depth_map": True},
        },
        keys.intrinsics: {"dtype": "float32", "shape": (3, 3), "names": None},
    }


def frame_from_item(item: dict, feats: dict) -> dict:
    """A dataset item (tensors, CHW images in [0, 1], depth (1, H, W) metres) -> an ``add_frame`` dict of
    the features ``feats`` (HWC uint8 images, depth maps (H, W, 1) float32 metres)."""
    out = {"task": item["task"]}
    for name, spec in feats.items():
        value = item[name]
        if spec["dtype"] in ("image", "video"):
            arr = value.numpy() if isinstance(value, torch.Tensor) else np.asarray(value)
            if spec.get("info", {}).get("is_depth_map"):
                out[name] = arr.reshape(spec["shape"]).astype(np.float32)  # (H, W, 1) metres, lossless TIFF
            else:
                out[name] = np.round(np.clip(arr.transpose(1, 2, 0), 0, 1) * 255).astype(
                    np.uint8
                )  # (H, W, 3)
        elif spec["dtype"] == "string":
            out[name] = str(value)
        else:
            arr = value.numpy() if isinstance(value, torch.Tensor) else np.asarray(value)
            out[name] = arr.astype(spec["dtype"]).reshape(spec["shape"])
    return out


class EpisodeWriter:
    """A dataset being written episode by episode, with its progress file (see the module docstring)."""

    def __init__(self, ds, progress_path: Path, progress: dict, resume_kwargs: dict):
        self.ds, self.progress_path, self.progress = ds, progress_path, progress
        self._resume_kwargs = resume_kwargs

    @classmethod
    def open(
        cls,
        root: Path,
        repo_id: str,
        progress_file: str,
        settings: dict,
        create: Callable[[Path], Any],
        tool: str,
        extra: dict | None = None,
        **resume_kwargs,
    ) -> EpisodeWriter:
        """Create the dataset with ``create(root)`` when ``root`` holds none (``extra`` seeds the progress
        file), else resume it. A different ``settings`` is a ValueError; a dataset whose episodes the
        progress file does not account for is a RuntimeError (it was changed outside ``tool``)."""
        from lerobot.datasets.lerobot_dataset import LeRobotDataset

        root = Path(root)
        path = root / progress_file
        if not (root / "meta" / "info.json").exists():
            if root.exists() and any(root.iterdir()):
                raise FileExistsError(
                    f"{root} exists and is not a LeRobot dataset; choose an empty or new directory"
                )
            progress = {
                "settings": settings,
                "repo_id": repo_id,
                "episodes": [],
                "pending": None,
                **(extra or {}),
            }
            writer = cls(create(root), path, progress, resume_kwargs)
            writer.save_progress()
            return writer
        if not path.exists():
            raise FileNotFoundError(
                f"{path} is missing: {root} was not written by {tool}; use a new directory"
            )
        progress = json.loads(path.read_text())
        if progress["settings"] != settings:
            raise ValueError(
                f"{root} was written by {tool} with {progress['settings']}, not {settings}; pass the same "
                "settings to resume, or use a new directory"
            )
        ds = LeRobotDataset.resume(repo_id, root=root, **resume_kwargs)
        episodes, pending = progress["episodes"], progress["pending"]
        if pending is not None and ds.meta.total_episodes == len(episodes) + 1:
            episodes.append(pending)  # killed between saving the episode and recording it: the disk has it
        progress["pending"] = None
        if ds.meta.total_episodes != len(episodes):
            raise RuntimeError(
                f"{root}: {ds.meta.total_episodes} episodes on disk but {path.name} lists {len(episodes)}; "
                f"the dataset was changed outside {tool}"
            )
        return cls(ds, path, progress, resume_kwargs)

    @property
    def episodes(self) -> list:
        """The entries of the saved episodes, in order."""
        return self.progress["episodes"]

    def write_episode(self, frames: list[dict], entry) -> None:
        """Add ``frames`` as one episode and make it durable; ``entry`` says what it was made from."""
        for frame in frames:
            self.ds.add_frame(frame)
        self.progress["pending"] = entry
        self.save_progress()
        self.ds = commit_episode(self.ds, **self._resume_kwargs)
        self.episodes.append(entry)
        self.progress["pending"] = None
        self.save_progress()

    def save_progress(self) -> None:
        """Write the progress file atomically (a kill leaves the old or the new file, never half of one)."""
        tmp = self.progress_path.with_suffix(".json.tmp")
        tmp.write_text(json.dumps(self.progress, indent=2))
        os.replace(tmp, self.progress_path)

    def close(self) -> None:
        """Drop the frames of an unsaved episode and finalize the dataset."""
        if self.ds.has_pending_frames():
            self.ds.clear_episode_buffer()
        self.ds.finalize()
