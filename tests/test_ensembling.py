"""Temporal ensembling of overlapping chunks (ACT's exponential weights)."""

import math

import pytest
import torch

from lerobot_gstvla.model.ensembling import TemporalEnsembler


def act_reference(chunks: list[torch.Tensor], coeff: float) -> list[torch.Tensor]:
    """Brute force: the action of step k averages chunk_{k-j}[:, j], weights exp(-m i), i = 0 the oldest."""
    t = chunks[0].shape[1]
    actions = []
    for k in range(len(chunks)):
        preds = [chunks[k - j][:, j] for j in reversed(range(min(k + 1, t)))]  # oldest first
        w = [math.exp(-coeff * i) for i in range(len(preds))]
        actions.append(sum(wi * p for wi, p in zip(w, preds, strict=True)) / sum(w))
    return actions


@pytest.mark.parametrize("coeff", [0.01, 0.0, 0.5, -0.3, 30.0])
def test_matches_act_weights_step_by_step(coeff):
    torch.manual_seed(0)
    chunks = [torch.randn(2, 5, 3) for _ in range(12)]
    ens = TemporalEnsembler(coeff, chunk_size=5)
    for got, want in zip((ens.update(c) for c in chunks), act_reference(chunks, coeff), strict=True):
        torch.testing.assert_close(got, want)


def test_first_step_returns_the_first_action_and_reset_forgets():
    ens = TemporalEnsembler(0.01, chunk_size=4)
    a = torch.arange(24.0).view(2, 4, 3)
    torch.testing.assert_close(ens.update(a), a[:, 0])
    second = ens.update(a + 100)
    assert (second > a[:, 1]).all() and (second < a[:, 0] + 100).all()  # a blend of both predictions
    ens.reset()
    torch.testing.assert_close(ens.update(a + 100), a[:, 0] + 100)


def test_consistent_chunks_give_the_planned_trajectory():
    """Chunks that agree on a trajectory (each re-planned from the current step) reproduce it exactly."""
    trajectory = torch.linspace(0, 1, 30)[None, :, None].expand(1, 30, 2)
    ens = TemporalEnsembler(0.01, chunk_size=6)
    out = [ens.update(trajectory[:, k : k + 6]) for k in range(20)]
    torch.testing.assert_close(torch.stack(out, dim=1), trajectory[:, :20])


def test_positive_coefficient_favours_older_predictions():
    ens = TemporalEnsembler(1.0, chunk_size=3)
    ens.update(torch.zeros(1, 3, 1))
    mixed = ens.update(torch.ones(1, 3, 1))  # old says 0, new says 1
    torch.testing.assert_close(mixed, torch.full((1, 1), 1 / (1 + math.e)))


def test_rejects_a_chunk_of_another_shape():
    ens = TemporalEnsembler(0.01, chunk_size=4)
    with pytest.raises(ValueError, match="chunks of 4"):
        ens.update(torch.zeros(1, 3, 2))
    ens.update(torch.zeros(1, 4, 2))
    with pytest.raises(ValueError, match="reset"):
        ens.update(torch.zeros(2, 4, 2))
