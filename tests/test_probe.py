"""gstvla-probe: the frames it reads, the mean baseline against a hand calculation, and probes that fit."""

import json

import numpy as np
import pytest
import torch
from synthetic_data import REPO_ID, save_untrained_checkpoint

from lerobot_gstvla.dacot.schema import SLICES
from lerobot_gstvla.experiments.probe import ProbeConfig, SoftArgmaxProbe, Tokens, probe
from lerobot_gstvla.scripts.cli_args import LocalDatasetArg


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory, tiny_config, synthetic_train):
    cfg = tiny_config()
    cfg.pretrained_path = save_untrained_checkpoint(cfg, synthetic_train, tmp_path_factory.mktemp("ckpt"))
    return cfg


def c1_of(ds) -> np.ndarray:
    return np.stack([np.asarray(ds[i]["observation.dacot"][SLICES["centroid"]]) for i in range(len(ds))])


def config(checkpoint, root, **kw) -> ProbeConfig:
    data = LocalDatasetArg(repo_id=REPO_ID, root=str(root))
    return ProbeConfig(policy=checkpoint, train=data, heldout=data, **kw)


def test_the_mean_baseline_and_probes_that_fit_their_frames(
    checkpoint, synthetic_root, synthetic_train, tmp_path
):
    out = tmp_path / "probe.json"
    (row,), own = probe(config(checkpoint, synthetic_root, reset_only=False, steps=300, out=str(out)))
    c1 = c1_of(synthetic_train)  # every synthetic frame has a valid c1 (the box centre)
    assert row["training frames"] == row["held-out frames"] == len(c1) == 24
    mean_cm = 100 * np.median(np.linalg.norm(c1 - c1.mean(0), axis=1))
    assert row["mean c1 (cm)"] == pytest.approx(mean_cm, rel=1e-5)
    # held-out = training here: both probes fit the frames below always answering the mean (1.3 cm: the
    # box drifts by a few pixels), the free attention pool to well under half of it
    for name in ("soft-argmax", "attention pool"):
        assert row[f"{name}, training (cm)"] == row[f"{name}, held-out (cm)"] < mean_cm
    assert row["attention pool, training (cm)"] < 0.5 * mean_cm
    saved = json.loads(out.read_text())
    assert saved["rows"] == [row] and saved["policy_dacot"] == own
    # the untrained policy's chains: the count that gave a c1 back, and an error only if one did
    assert 0 <= own["parsed"] <= 24 and (own["parsed"] > 0) == (own["c1 (cm)"] is not None)


def test_reset_only_reads_the_first_frame_of_each_episode(checkpoint, synthetic_root, synthetic_train):
    rows, own = probe(config(checkpoint, synthetic_root, frames=[1, 0], steps=5, policy_cot=False))
    assert own is None
    assert [r["training frames"] for r in rows] == [1, 2] and rows[0]["held-out frames"] == 2
    first = c1_of(synthetic_train)[[0, 12]]  # frames 0 of the two 12-frame episodes
    assert rows[1]["mean c1 (cm)"] == pytest.approx(100 * np.linalg.norm(first[0] - first[1]) / 2, rel=1e-5)


def test_the_soft_argmax_answers_the_weighted_gaussian_mean():
    probe_net = SoftArgmaxProbe(dim=4)
    for p in probe_net.parameters():
        torch.nn.init.zeros_(p)  # equal scores, no offset: the plain mean of the valid Gaussians
    means = torch.tensor([[[0.0, 0.0, 1.0], [0.2, 0.0, 1.0], [5.0, 5.0, 5.0]]])
    x = Tokens(torch.ones(1, 3, 4), torch.tensor([[True, True, False]]), means, torch.zeros(1, 3))
    assert torch.allclose(probe_net(x), torch.tensor([[0.1, 0.0, 1.0]]))


def test_both_datasets_are_required(checkpoint):
    with pytest.raises(ValueError, match="--heldout.root"):
        ProbeConfig(policy=checkpoint, train=LocalDatasetArg(root="x")).validate()
