"""Episode-durable writing of a LeRobotDataset, shared by ``gstvla-record`` and ``gstvla-annotate``.

LeRobot keeps the current data file's Parquet writer and a buffer of episode metadata open until
``finalize()``: a process killed (SIGKILL, power loss) after ``save_episode`` leaves a dataset that
cannot be loaded, and the saved episodes are lost. :func:`commit_episode` finalizes after every episode
and reopens the dataset with ``LeRobotDataset.resume``, which starts the next episode in a new data
file: after each saved episode the dataset on disk is complete and loadable. The cost is one data and
one metadata file per episode, and reopening rereads the metadata: measured on a 2-core CPU, 0.09 s
after the first episode growing to 0.34 s after the 40th (``save_episode`` itself takes 0.04 s), so a
recording of thousands of episodes should be split over several datasets until LeRobot can flush its
writers without closing the dataset.
"""

from __future__ import annotations

from pathlib import Path


def commit_episode(ds, **resume_kwargs):
    """``ds.save_episode()``, then make it durable; returns the dataset to keep writing to."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds.save_episode()
    ds.finalize()
    return LeRobotDataset.resume(ds.repo_id, root=Path(ds.root), **resume_kwargs)
