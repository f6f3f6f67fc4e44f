"""docs/method.md §6: temporal ensembling of overlapping action chunks (ACT's scheme).

The policy is queried at every control step and predicts a chunk of T future actions. The action
executed at step k is the weighted mean of every prediction made for step k so far: the chunk issued
at step k gives its action 0, the one from step k-1 its action 1, ..., at most T predictions. Like ACT,
the weight of the i-th prediction of a step, counted from the oldest (i = 0), is ``exp(-m i)``: with
``m > 0`` older predictions weigh more (smoother, slower to react), ``m = 0`` is a plain mean and
``m < 0`` favours the newest chunk.

The paper quotes a temporal-ensembling weight "delta_t = 0.01 s". A weight is not a duration; we read
it as ACT's coefficient ``m = 0.01`` (ACT's default, a dimensionless decay per control step): the
weights of the T = 10 predictions of a step then range over exp(-0.09) = 0.91 .. 1, an almost uniform
average. (Read as ``m = dt / tau`` with a 0.01 s control period, the same m means tau = 1 s.)

Normalised, the weight of a prediction depends only on its offset j in its chunk (j = 0 the newest):
``exp(-m i) / sum = exp(m j) / sum``, so the running state is a (B, T, A) weighted sum and a (T,) weight
sum per future step, shifted by one at every update (O(T A) per step, no history list).
"""

from __future__ import annotations

import torch
from torch import Tensor


class TemporalEnsembler:
    """``reset()`` at each episode start, then ``update(chunk (B, T, A)) -> action (B, A)`` every step."""

    def __init__(self, coeff: float, chunk_size: int):
        self.coeff, self.chunk_size = coeff, chunk_size
        # weight of a prediction at chunk offset j, scaled so the largest is 1 (no overflow for any m)
        offsets = torch.arange(chunk_size, dtype=torch.float64)
        self.offset_weight = torch.exp(coeff * offsets - max(0.0, coeff) * (chunk_size - 1))  # (T,)
        self.reset()

    def reset(self) -> None:
        self.weighted_sum: Tensor | None = None  # (B, T, A): sum of w * action for steps k .. k+T-1
        self.weight_sum: Tensor | None = None  # (T,)

    def update(self, chunk: Tensor) -> Tensor:
        b, t, a = chunk.shape
        if t != self.chunk_size:
            raise ValueError(f"TemporalEnsembler expects chunks of {self.chunk_size} steps, got {t}")
        w = self.offset_weight.to(chunk.device)  # (T,) float64
        contribution = chunk.double() * w[None, :, None]  # (B, T, A)
        if self.weighted_sum is None:
            self.weighted_sum, self.weight_sum = contribution, w.clone()
        else:
            if self.weighted_sum.shape[0] != b or self.weighted_sum.shape[2] != a:
                raise ValueError(
                    f"chunk shape {(b, t, a)} differs from earlier ones "
                    f"{tuple(self.weighted_sum.shape)}: call reset() between episodes"
                )
            self.weighted_sum = self.weighted_sum + contribution
            self.weight_sum = self.weight_sum + w
        action = self.weighted_sum[:, 0] / self.weight_sum[0]  # (B, A)
        # advance one step: drop the executed step, open an empty slot at the far end
        self.weighted_sum = torch.cat([self.weighted_sum[:, 1:], self.weighted_sum.new_zeros(b, 1, a)], dim=1)
        self.weight_sum = torch.cat([self.weight_sum[1:], self.weight_sum.new_zeros(1)])
        return action.to(chunk.dtype)
