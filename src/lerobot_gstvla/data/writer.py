"""Resumable, episode-durable writing of a LeRobotDataset: the one protocol of ``gstvla-record`` and
``gstvla-annotate``.

A progress file inside the dataset (``meta/gstvla_<tool>.json``) holds the settings of the run, one
entry per saved episode (what it was made from: an env seed, a source episode index), the entries
written since the last commit (``pending``), and whatever else the tool keeps there. Episodes are kept
in memory and committed ``commit_every`` at a time: add their frames, save them, make them durable,
record their entries as saved. A process killed at any point leaves a dataset that loads with every
episode committed before it, and :meth:`EpisodeWriter.open` resumes it: pending entries whose episodes
reached the disk count as saved, those that did not are :attr:`EpisodeWriter.lost` (the tool redoes
them), and a run with other settings is refused.

Durability: LeRobot keeps the current data file's Parquet writer and a buffer of episode metadata open
until ``finalize()``, so a process killed after ``save_episode`` leaves a dataset that cannot be loaded.
:func:`commit_episodes` finalizes after each batch and reopens the dataset with
``LeRobotDataset.resume``, which starts the next batch in a new data file. Reopening rereads the metadata
of every file so far, a cost that grows with the number of commits: committing after every episode, a
384-episode recording on a 2-core CPU went from 1.2 s to 5.4 s per episode by its 217th, 83 % of the time
in ``resume`` (py-spy). Batches of :data:`COMMIT_EVERY` episodes keep that cost a small part of the
recording; a kill loses at most the batch in memory.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from lerobot_gstvla.data.depth import depth_as_recorded, metric_depth
from lerobot_gstvla.keys import CameraKeys

COMMIT_EVERY = 16  # episodes written per durable commit (the module docstring)


def commit_episodes(ds, episodes: list[list[dict]], **resume_kwargs):
    """Add and save each episode's frames, then make them durable; returns the dataset to keep writing to."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    for frames in episodes:
        for frame in frames:
            ds.add_frame(frame)
        ds.save_episode()
    ds.finalize()
    return LeRobotDataset.resume(ds.repo_id, root=Path(ds.root), **resume_kwargs)


def camera_features(camera: str, height: int, width: int, video: bool) -> dict:
    """LeRobot features of one RGB-D camera, as LeRobot's recorder writes a RealSense with depth (RGB, and
    ``<cam>_depth`` uint16 millimetres, both videos or both images), plus the per-frame K a simulator
    gives."""
    keys = CameraKeys(camera)
    names = ["height", "width", "channels"]
    dtype = "video" if video else "image"
    return {
        keys.image: {"dtype": dtype, "shape": (height, width, 3), "names": names},
        keys.depth: {
            "dtype": dtype,
            "shape": (height, width, 1),
            "names": names,
            "info": {"is_depth_map": True},
        },
        keys.intrinsics: {"dtype": "float32", "shape": (3, 3), "names": None},
    }


def carried_info(feature: dict) -> dict | None:
    """What a copy of a dataset keeps of a feature's info: the depth-map flag and stored unit, and the
    camera calibration (gstvla-intrinsics); LeRobot rewrites the codec fields itself."""
    info = feature.get("info") or {}
    kept = {k: v for k, v in info.items() if k in ("is_depth_map", "depth_unit") or k.startswith("camera.")}
    return kept or None


def frame_from_item(item: dict, feats: dict) -> dict:
    """A dataset item (tensors, CHW images in [0, 1], depth (1, H, W) metres as read with
    ``depth_output_unit="m"``) -> an ``add_frame`` dict of the features ``feats`` (HWC uint8 images; depth
    maps (H, W, 1) in the feature's stored unit: uint16 millimetres for ``depth_unit`` "mm", float32
    metres otherwise, invalid = 0)."""
    out = {"task": item["task"]}
    for name, spec in feats.items():
        value = item[name]
        if spec["dtype"] in ("image", "video"):
            arr = value.numpy() if isinstance(value, torch.Tensor) else np.asarray(value)
            info = spec.get("info") or {}
            if info.get("is_depth_map"):
                depth = metric_depth(arr.reshape(spec["shape"]).astype(np.float32))  # (H, W, 1) metres
                out[name] = depth_as_recorded(depth) if info.get("depth_unit") == "mm" else depth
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

    def __init__(
        self,
        ds,
        progress_path: Path,
        progress: dict,
        resume_kwargs: dict,
        commit_every: int = COMMIT_EVERY,
        lost: list | None = None,
    ):
        if commit_every < 1:
            raise ValueError(f"commit_every={commit_every}: commit at least every episode (>= 1)")
        self.ds, self.progress_path, self.progress = ds, progress_path, progress
        self._resume_kwargs, self.commit_every = resume_kwargs, commit_every
        self._queue: list[list[dict]] = []  # frames of the pending entries, in order
        self.lost = lost or []  # entries pending when an earlier run was killed, not on disk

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
        commit_every: int = COMMIT_EVERY,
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
                "pending": [],
                **(extra or {}),
            }
            writer = cls(create(root), path, progress, resume_kwargs, commit_every)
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
        if pending is None:
            pending = []
        elif not isinstance(pending, list):
            pending = [pending]  # a progress file of the one-episode commits before COMMIT_EVERY
        lost = []
        if pending and ds.meta.total_episodes == len(episodes) + len(pending):
            episodes += pending  # killed between committing the batch and recording it: the disk has it
        else:
            lost = pending
        progress["pending"] = []
        if ds.meta.total_episodes != len(episodes):
            raise RuntimeError(
                f"{root}: {ds.meta.total_episodes} episodes on disk but {path.name} lists {len(episodes)}; "
                f"the dataset was changed outside {tool}"
            )
        return cls(ds, path, progress, resume_kwargs, commit_every, lost)

    @property
    def episodes(self) -> list:
        """The entries of the committed episodes, in order (the list itself: it grows at each commit)."""
        return self.progress["episodes"]

    @property
    def entries(self) -> list:
        """The entries of every episode written so far, committed or pending."""
        return self.progress["episodes"] + self.progress["pending"]

    def write_episode(self, frames: list[dict], entry) -> None:
        """Add ``frames`` as one episode (``entry`` says what it was made from); every ``commit_every``
        episodes the pending ones are committed."""
        self._queue.append(frames)
        self.progress["pending"].append(entry)
        if len(self._queue) >= self.commit_every:
            self.commit()
        else:
            self.save_progress()

    def commit(self) -> None:
        """Save the pending episodes and make them durable."""
        if not self._queue:
            return
        self.save_progress()  # the pending entries, before their episodes can reach the disk
        queue, self._queue = self._queue, []  # a failed commit is not retried by close()
        self.ds = commit_episodes(self.ds, queue, **self._resume_kwargs)
        self.episodes.extend(self.progress["pending"])
        self.progress["pending"] = []
        self.save_progress()

    def save_progress(self) -> None:
        """Write the progress file atomically (a kill leaves the old or the new file, never half of one)."""
        tmp = self.progress_path.with_suffix(".json.tmp")
        tmp.write_text(json.dumps(self.progress, indent=2))
        os.replace(tmp, self.progress_path)

    def close(self) -> None:
        """Commit the pending episodes, drop the frames of an unsaved one and finalize the dataset."""
        self.commit()
        if self.ds.has_pending_frames():
            self.ds.clear_episode_buffer()
        self.ds.finalize()


def rename_feature(dataset, old: str, new: str, output_dir: Path, repo_id: str | None = None):
    """A copy of ``dataset`` in ``output_dir`` whose feature ``old`` is called ``new``, with LeRobot's own
    ``add_features`` then ``remove_feature`` (a copy of the column, then the original dropped; LeRobot has
    no rename): e.g. ``observation.image`` of a single-camera Hub dataset (lerobot/metaworld_mt50) as the
    camera ``observation.images.corner2`` GST-VLA reads. Image and array features; a video is refused."""
    import shutil

    from lerobot.datasets.dataset_tools import add_features, remove_feature

    if old not in dataset.meta.features:
        raise KeyError(f"{old} is not a feature of {dataset.root}; features: {sorted(dataset.meta.features)}")
    if new in dataset.meta.features:
        raise ValueError(f"{new} is already a feature of {dataset.root}")
    spec = dict(dataset.meta.features[old])
    if spec["dtype"] == "video":
        raise ValueError(f"{old} is a video: LeRobot's add_features copies data columns, not video files")
    output_dir = Path(output_dir)
    staging = output_dir.with_name(f".{output_dir.name}.copy")
    shutil.rmtree(staging, ignore_errors=True)
    copy = add_features(dataset, {new: (lambda row, _ep, _t: row[old], spec)}, output_dir=staging)
    try:
        return remove_feature(copy, [old], output_dir=output_dir, repo_id=repo_id or dataset.repo_id)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
