"""DA-CoT accuracy and control-loop latency of a checkpoint on held-out annotated frames (docs/method.md §8),
and its loss terms on training and held-out frames (the generalisation gap).

For each frame: the policy generates its DA-CoT and an action chunk; the text is parsed back into a
record and compared with the frame's annotation (``observation.dacot``): median c1 / c2 / c4 errors in
cm over the frames where both sides have the thought, and the parse rate (the share of frames whose
text gives back, readable, every field the annotation has, over the frames whose annotation has any). Latency is timed per phase inside the
model (encode, GST, DA-CoT, ODE) plus the preprocessor, batch 1.
"""

from __future__ import annotations

import statistics
import time
from pathlib import Path

import numpy as np
import torch

from lerobot_gstvla.dacot.schema import FIELDS, DaCoT, median_errors, parse, thought_errors
from lerobot_gstvla.keys import OBS_DACOT, OBS_DACOT_VALID

THOUGHT_OF = {f.name: f.thought for f in FIELDS}


def load_policy(ckpt: Path, config=None):
    """The checkpoint's policy (eval mode) and its preprocessor (registered steps only); ``config``: the
    checkpoint's config as a command parsed it (with its ``--policy.*`` overrides), else the saved one."""
    import lerobot_policy_gstvla  # noqa: F401
    from lerobot_gstvla.policy.modeling_gstvla import GSTVLAPolicy
    from lerobot_gstvla.policy.processor_gstvla import make_gstvla_pre_post_processors_from_pretrained

    policy = GSTVLAPolicy.from_pretrained(ckpt, config=config).eval()
    pre, _ = make_gstvla_pre_post_processors_from_pretrained(policy.config, ckpt)
    return policy, pre


def cot_accuracy_and_latency(ckpt: Path, root: Path, repo_id: str, n_frames: int) -> dict:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    policy, pre = load_policy(ckpt)
    ds = LeRobotDataset(repo_id, root=root, depth_output_unit="m")
    thoughts = set(policy.config.reasoning.thoughts)
    rows, parsed_ok, phases, tokens = (
        [],
        [],
        {k: [] for k in ("pre", "encode", "gst", "cot", "ode", "total")},
        [],
    )
    for i in np.linspace(0, len(ds) - 1, min(n_frames, len(ds))).astype(int).tolist():
        frame = ds[i]
        t0 = time.perf_counter()
        batch = pre(dict(frame.items()))
        t1 = time.perf_counter()
        timings: dict[str, float] = {}
        policy.predict_action_chunk(batch, timings=timings)
        phases["pre"].append(1e3 * (t1 - t0))
        phases["total"].append(1e3 * (time.perf_counter() - t0))
        for k in ("encode", "gst", "cot", "ode"):
            phases[k].append(timings[k])
        text = policy.last_cot[0]
        tokens.append(len(policy.model.tokenizer(text, add_special_tokens=False)["input_ids"]) + 1)
        truth = DaCoT.from_vector(frame[OBS_DACOT].numpy(), frame[OBS_DACOT_VALID].numpy())
        result = parse(text)
        rows.append(thought_errors(result.record, truth))
        expected = [f for f, v in vars(truth).items() if v is not None and THOUGHT_OF[f] in thoughts]
        if expected:  # frames whose annotation has nothing to say do not count
            parsed_ok.append(all(getattr(result.record, f) is not None for f in expected))
    med = median_errors(rows)
    lat = {k: statistics.median(v) for k, v in phases.items()}
    lat["per_step"] = lat["total"] / policy.config.n_action_steps
    return {
        "frames": len(rows),
        "c1_cm": med["median_c1_cm"],
        "c2_cm": med["median_c2_cm"],
        "c4_cm": med["median_c4_cm"],
        "n": {k: med[f"n_{k}"] for k in ("c1_cm", "c2_cm", "c4_cm")},
        "parse_rate": float(np.mean(parsed_ok)) if parsed_ok else float("nan"),
        "parse_frames": len(parsed_ok),
        "cot_tokens": float(np.median(tokens)),
        "latency_ms": lat,
        "n_action_steps": policy.config.n_action_steps,
        "threads": torch.get_num_threads(),
        "example_cot": policy.last_cot[0],
    }


LOSS_TERMS = ("flow_loss", "cot_loss", "depth_loss")


def loss_terms(ckpt: Path, datasets: dict[str, Path], n_frames: int = 160, repeats: int = 2) -> dict:
    """Mean loss terms of the checkpoint on ``n_frames`` evenly spaced frames of each dataset (name ->
    root), with the training objective itself: the annotated DA-CoT as the teacher-forced text, a
    flow time and noise drawn per frame (``repeats`` draws, seeded, so every checkpoint and dataset sees
    the same draws), the renderer's random rays. On the training frames it is what the training log
    reports; on held-out demonstrations the difference is what the policy memorised."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata

    policy, pre = load_policy(ckpt)
    out = {}
    for name, root in datasets.items():
        fps = LeRobotDatasetMetadata(f"local/{name}", root=root).fps
        chunk = {"action": [i / fps for i in policy.config.action_delta_indices]}
        ds = LeRobotDataset(f"local/{name}", root=root, depth_output_unit="m", delta_timestamps=chunk)
        frames = np.linspace(0, len(ds) - 1, min(n_frames, len(ds))).astype(int).tolist()
        loader = torch.utils.data.DataLoader(torch.utils.data.Subset(ds, frames), batch_size=16)
        terms: dict[str, list[float]] = {k: [] for k in LOSS_TERMS}
        torch.manual_seed(0)
        with torch.no_grad():
            for _ in range(repeats):
                for batch in loader:
                    n = len(batch["index"])
                    _, t = policy.forward(pre(batch))
                    for k in LOSS_TERMS:
                        terms[k].append(t[k] * n)
        out[name] = {k: float(sum(v) / (repeats * len(frames))) for k, v in terms.items()}
        out[name]["frames"] = len(frames)
    return out
