"""Episode-durable writing of a LeRobotDataset, shared by ``gstvla-record`` and ``gstvla-annotate``.

LeRobot keeps the current data file's Parquet writer and a buffer of episode metadata open until
``finalize()``: a process killed (SIGKILL, power loss) after ``save_episode`` leaves a dataset that
cannot be loaded, and the saved episodes are lost. :func:`commit_episode` finalizes after every episode
and reopens the dataset with ``LeRobotDataset.resume``, which starts the next episode in a new data
file: after each saved episode the dataset on disk is complete and loadable, at the cost of one data
file per episode and about half a second per episode (finalize and reopen) on a 2-core CPU.
"""

from __future__ import annotations

from pathlib import Path


def commit_episode(ds, **resume_kwargs):
    """``ds.save_episode()``, then make it durable; returns the dataset to keep writing to."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds.save_episode()
    ds.finalize()
    return LeRobotDataset.resume(ds.repo_id, root=Path(ds.root), **resume_kwargs)
