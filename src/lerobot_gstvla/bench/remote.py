"""Remote inference against local: what one action chunk costs through LeRobot's policy server.

A tiny GST-VLA for an SO-101 with a RealSense (RGB, depth, 6 joints) is served by ``gstvla-serve`` on
127.0.0.1 (a subprocess, LeRobot's Zenoh transport); LeRobot's ``RemoteClient`` sends it observations
as ``lerobot-rollout --inference.type=remote`` does with ``--robot.type=so101_follower_packed_depth``:
RGB and the packed depth map as raw images, the joints as a tensor. Per camera resolution the table
gives the median round trip of one chunk, the same chunk computed in this process by the same
``PolicyRunner`` the server runs (local), their difference (transport, codec, unpacking) and the bytes
of one request as the client publishes it.

    python -m lerobot_gstvla.bench.remote [--quick]
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import tempfile
import time
import uuid
from pathlib import Path

import numpy as np
import torch

from lerobot_gstvla.bench.cli import section_main
from lerobot_gstvla.bench.timing import time_ms

DEPLOYMENT, SEMANTICS, TASK = "gstvla-bench", "so101-rgbd-bench", "pick up the red cube"
JOINTS = [
    f"{m}.pos" for m in ("shoulder_pan", "shoulder_lift", "elbow_flex", "wrist_flex", "wrist_roll", "gripper")
]
RESOLUTIONS = ((480, 640), (240, 320))  # a RealSense at LeRobot's default, and at half
FPS = 10


def _checkpoint(root: Path, height: int, width: int) -> Path:
    """A tiny GST-VLA with random weights for the SO-101 + RealSense features at ``height`` x ``width``."""
    from lerobot.configs.types import FeatureType, PolicyFeature
    from lerobot.policies.factory import make_pre_post_processors

    from lerobot_gstvla.policy.configuration_gstvla import GSTVLAConfig
    from lerobot_gstvla.policy.modeling_gstvla import GSTVLAPolicy

    f = 615.0 * width / 640  # a D435's colour focal length at this width
    cfg = GSTVLAConfig.tiny(
        device="cpu",
        push_to_hub=False,
        intrinsics={"front": [[f, 0, width / 2], [0, f, height / 2], [0, 0, 1]]},
    )
    cfg.input_features = {
        "observation.images.front": PolicyFeature(FeatureType.VISUAL, (3, height, width)),
        "observation.images.front_depth": PolicyFeature(FeatureType.VISUAL, (1, height, width)),
        "observation.state": PolicyFeature(FeatureType.STATE, (6,)),
    }
    cfg.output_features = {"action": PolicyFeature(FeatureType.ACTION, (6,))}
    stats = {k: {"mean": torch.zeros(6), "std": torch.ones(6)} for k in ("observation.state", "action")}
    torch.manual_seed(0)
    cfg.validate_features()
    policy = GSTVLAPolicy(cfg)
    pre, post = make_pre_post_processors(cfg, dataset_stats=stats)
    ckpt = root / f"ckpt_{height}x{width}"
    for part in (policy, pre, post):
        part.save_pretrained(ckpt)
    return ckpt


def _yaml(ckpt: Path, port: int, height: int, width: int, path: Path) -> Path:
    names = json.dumps(JOINTS)
    img = f"shape: [{height}, {width}, 3], dtype: uint8, kind: rgb, semantics: {SEMANTICS}"
    path.write_text(
        "\n".join(
            [
                f"deployment: {DEPLOYMENT}",
                f"model: {{repo_or_path: {ckpt}, device: cpu}}",
                f"semantics: {SEMANTICS}",
                "features:",
                f"  - {{name: observation.images.front, {img}}}",
                f"  - {{name: observation.images.front_depth_packed, {img}}}",
                f"  - {{name: observation.state, shape: [6], dtype: float32, names: {names}, semantics: {SEMANTICS}}}",
                f"action_feature: {{name: action, shape: [6], dtype: float32, names: {names}, semantics: {SEMANTICS}}}",
                f"execution: {{supported_modes: [chunk], action_fps: {FPS}, warmup_calls: 1}}",
                f'zenoh: {{listen_endpoints: ["tcp/127.0.0.1:{port}"]}}',
            ]
        )
        + "\n"
    )
    return path


def _observation(height: int, width: int) -> dict[str, np.ndarray]:
    from lerobot_gstvla.data.depth import pack_depth

    rng = np.random.default_rng(0)
    depth = np.full((height, width), 800, np.uint16)
    depth[height // 3 : height // 2, width // 3 : width // 2] = 720
    return {
        "observation.images.front": rng.integers(0, 255, (height, width, 3), dtype=np.uint8),
        "observation.images.front_depth_packed": pack_depth(depth),
        "observation.state": np.zeros(6, np.float32),
    }


def chunk_request(client, values: dict, task: str = TASK):
    """One chunk request for LeRobot's ``RemoteClient.infer``, as its remote engine builds one: the
    observation ``values``, an empty queue, the client's generation."""
    from lerobot.inference import ChunkRequest, ExecutionMode, ObservationSnapshot
    from lerobot.policies import QueueSnapshot

    obs = ObservationSnapshot(values, time.monotonic(), task, observation_id=uuid.uuid4().hex)
    return ChunkRequest(
        obs,
        QueueSnapshot(client.generation, 0, 0, None, None, ()),
        uuid.uuid4().hex,
        client.generation,
        ExecutionMode.CHUNK,
        0,
        time.monotonic(),
    )


def _serve(yaml: Path, log: Path) -> subprocess.Popen:
    proc = subprocess.Popen(
        [str(Path(sys.executable).parent / "gstvla-serve"), f"--config_path={yaml}"],
        env={**os.environ, "HF_HUB_OFFLINE": "1"},
        stdout=open(log, "w"),  # noqa: SIM115  (the server's log, closed with the process)
        stderr=subprocess.STDOUT,
    )
    deadline = time.monotonic() + 300
    while "warmed up; serving" not in log.read_text():
        if proc.poll() is not None or time.monotonic() > deadline:
            raise RuntimeError(f"gstvla-serve did not start:\n{log.read_text()[-3000:]}")
        time.sleep(0.5)
    time.sleep(1.0)
    return proc


def _rows(root: Path, height: int, width: int, repeats: int) -> list[dict]:
    import draccus
    from lerobot.inference import ObservationSnapshot, RemoteInferenceConfig
    from lerobot.remote_inference import RemoteClient, ServerConfig

    from lerobot_gstvla.scripts.serve import load_deployment

    ckpt = _checkpoint(root, height, width)
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    yaml = _yaml(ckpt, port, height, width, root / f"server_{height}.yaml")
    values = _observation(height, width)

    # local: the server's own runner, in this process
    with open(yaml) as f:
        server_cfg = draccus.load(ServerConfig, f)  # the YAML gstvla-serve reads
    runner, _ = load_deployment(server_cfg)
    snapshot = ObservationSnapshot(values, time.monotonic(), TASK, observation_id="local")
    local = time_ms(lambda: runner.predict(snapshot), repeats, warmup=1)
    runner.reset(full=True)

    proc = _serve(yaml, root / f"server_{height}.log")
    try:
        cfg = RemoteInferenceConfig(
            endpoint=f"tcp/127.0.0.1:{port}", deployment=DEPLOYMENT, semantics=SEMANTICS, chunk_merge="append"
        )
        client = RemoteClient.connect(cfg)
        client.admit(
            features=tuple(server_cfg.features),
            action_feature=server_cfg.action_feature,
            semantics=SEMANTICS,
            action_interval=1.0 / FPS,
            mode="chunk",
        )
        sent: list[int] = []
        publish = client.transport.publish

        def counting(key, payload):  # the bytes the client puts on the wire per request
            sent.append(len(payload))
            return publish(key, payload)

        client.transport.publish = counting
        remote = time_ms(lambda: client.infer(chunk_request(client, values)), repeats, warmup=1)
        client.close()
    finally:
        proc.terminate()
        proc.wait(timeout=30)
    per_request = int(np.median(sent))
    res = f"{width}x{height}"
    return [
        {"name": f"remote chunk {res}", "ms": remote.median_ms, "request_kb": per_request / 1024},
        {"name": f"local chunk {res}", "ms": local.median_ms},
        {"name": f"remote - local {res}", "ms": remote.median_ms - local.median_ms},
    ]


def run(quick: bool = False) -> list[dict]:
    repeats = 3 if quick else 20
    with tempfile.TemporaryDirectory() as tmp:
        sizes = RESOLUTIONS[:1] if quick else RESOLUTIONS
        return [row for h, w in sizes for row in _rows(Path(tmp), h, w, repeats)]


if __name__ == "__main__":
    section_main("remote")
