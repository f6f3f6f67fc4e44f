"""What the run-time DA-CoT confidence costs an inference (docs/speed.md §3).

``GSTVLAPolicy.last_cot_confidence`` parses each generated chain and scores its c1 against the depth map
on the CPU (:func:`lerobot_gstvla.dacot.confidence.depth_agreement`). The policy computes it only when
something reads it or ``--policy.cot_log`` is set. Rows, on the tiny preset at batch 1 (the inputs of
:mod:`lerobot_gstvla.bench.policies`, random weights, so the chain runs to its 60-token cap):

- ``predict_action_chunk``: one inference as ``lerobot-eval`` runs it without ``cot_log``;
- ``predict_action_chunk + last_cot_confidence``: the same inference, then the confidence read;
- ``confidence of a learned chain``: the confidence alone (parse, the depth map to the CPU, the 5 x 5
  window's median) of a complete rendered chain whose c1 projects into the image, the case a trained
  policy meets; the untrained chain has no c1 and returns before the depth lookup.

The two inference rows alternate call by call, so a load that changes during the run reaches both.

    python -m lerobot_gstvla.bench.confidence_cost [--quick]
"""

from __future__ import annotations

import statistics
import time

import torch

from lerobot_gstvla.bench.cli import section_main
from lerobot_gstvla.bench.policies import _gstvla
from lerobot_gstvla.dacot.confidence import depth_agreement
from lerobot_gstvla.dacot.schema import DaCoT, parse, render
from lerobot_gstvla.keys import CameraKeys


def _ms(fn) -> float:
    start = time.perf_counter()
    fn()
    return 1e3 * (time.perf_counter() - start)


def run(quick: bool = False) -> list[dict]:
    repeats = 5 if quick else 40
    torch.manual_seed(0)
    policy, batch = _gstvla()
    policy.eval()
    obs = batch(1, "chunk")

    def plain():
        policy.predict_action_chunk(obs)

    def with_confidence():
        policy.predict_action_chunk(obs)
        return policy.last_cot_confidence

    plain()  # warm-up
    with_confidence()
    times: dict[str, list[float]] = {"plain": [], "confidence": []}
    for _ in range(repeats):
        times["plain"].append(_ms(plain))
        times["confidence"].append(_ms(with_confidence))
    a, b = statistics.median(times["plain"]), statistics.median(times["confidence"])

    keys = CameraKeys("front")
    depth, K = obs[keys.depth], obs[keys.intrinsics]  # (1, 1, H, W) metres, (1, 3, 3)
    text = render(  # the inputs' own record (bench.policies): c1 on the box 0.72 m away
        DaCoT(
            centroid=(0.02, -0.01, 0.72),
            contact_offset=(0.0, -0.025, 0.0),
            approach_normal=(0.0, 0.0, 1.0),
            object_to_target=(0.1, 0.0, 0.0),
            object_to_table=(0.0, 0.02, 0.0),
            pre_grasp=(0.0, 0.0, 0.05, 0.0, 0.0, 0.0),
            grasp=(0.0, 0.0, 0.02, 0.0, 0.0, 0.0),
            retract=(0.0, 0.0, -0.05, 0.0, 0.0, 0.0),
        )
    )

    def learned():
        record = parse(text).record
        d, k = depth[:, 0].float().cpu().numpy(), K.double().cpu().numpy()
        return depth_agreement(record.centroid, d[0], k[0])

    conf, _ = learned()
    if not conf > 0.5:
        raise RuntimeError(f"the rendered chain's c1 does not lie on the depth map (confidence {conf})")
    alone = statistics.median(_ms(learned) for _ in range(max(repeats, 200)))
    base = {"section": "confidence", "preset": "tiny", "batch": 1, "repeats": repeats}
    return [
        {"name": "predict_action_chunk", "ms": a, **base},
        {"name": "predict_action_chunk + last_cot_confidence", "ms": b, "extra_ms": b - a, **base},
        {"name": "confidence of a learned chain", "ms": alone, **base},
    ]


if __name__ == "__main__":
    section_main("confidence")
