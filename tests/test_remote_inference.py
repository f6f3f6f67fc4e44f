"""Remote inference through LeRobot 0.7.1's own server and protocol: ``gstvla-serve`` (LeRobot's policy
server with a geometric warm-up) serves a tiny GST-VLA checkpoint on localhost, a ``RemoteClient`` gets action chunks from it, and a malformed
observation gets a clear error while the server keeps serving."""

from __future__ import annotations

import os
import socket
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.policies.factory import make_policy, make_pre_post_processors
from paths import BIN
from synthetic_data import ACTION_DIM, REPO_ID, SIZE, STATE_DIM, TASKS, K

import lerobot_policy_gstvla  # noqa: F401

DEPLOYMENT, SEMANTICS = "gstvla-tiny", "gstvla-test-v1"


def test_warmup_observation_is_geometric():
    from lerobot_gstvla.scripts.serve import warmup_values

    values = warmup_values(features()[0])
    K = values["observation.intrinsics.front"]
    np.testing.assert_allclose(K, [[SIZE, 0, SIZE / 2], [0, SIZE, SIZE / 2], [0, 0, 1]])
    assert np.linalg.det(K) > 0 and (values["observation.images.front_depth"] == 1.0).all()
    assert values["observation.images.front"].dtype == np.uint8 and not values["observation.state"].any()


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def features():
    from lerobot.utils.feature_spec import FeatureSpec

    def spec(name, shape, dtype, kind="tensor"):
        return FeatureSpec(name, shape, dtype, kind, semantics=SEMANTICS)

    return (
        spec("observation.images.front", (SIZE, SIZE, 3), "uint8", "rgb"),
        spec("observation.images.front_depth", (1, SIZE, SIZE), "float32"),
        spec("observation.intrinsics.front", (3, 3), "float32"),
        spec("observation.state", (STATE_DIM,), "float32"),
    ), spec("action", (ACTION_DIM,), "float32")


@pytest.fixture(scope="module")
def server(tmp_path_factory, synthetic_root, tiny_config):
    tmp = tmp_path_factory.mktemp("serve")
    ds = LeRobotDataset(REPO_ID, root=synthetic_root, depth_output_unit="m")
    torch.manual_seed(0)
    cfg = tiny_config()
    policy = make_policy(cfg, ds_meta=ds.meta)
    pre, post = make_pre_post_processors(cfg, dataset_stats=ds.meta.stats)
    ckpt = tmp / "ckpt"
    for part in (policy, pre, post):
        part.save_pretrained(ckpt)
    port = free_port()
    feats, action = features()
    yaml = [
        f"deployment: {DEPLOYMENT}",
        f"model: {{repo_or_path: {ckpt}, device: cpu}}",
        f"semantics: {SEMANTICS}",
        "features:",
    ]
    yaml += [
        f"  - {{name: {f.name}, shape: {list(f.shape)}, dtype: {f.dtype}, kind: {f.kind}, semantics: {SEMANTICS}}}"
        for f in feats
    ]
    yaml += [
        f"action_feature: {{name: action, shape: [{ACTION_DIM}], dtype: float32, semantics: {SEMANTICS}}}",
        "execution: {supported_modes: [chunk], action_fps: 10, warmup_calls: 1}",
        f'zenoh: {{listen_endpoints: ["tcp/127.0.0.1:{port}"]}}',
    ]
    (tmp / "server.yaml").write_text("\n".join(yaml) + "\n")
    log = open(tmp / "server.log", "w")  # noqa: SIM115  (held by the server process, closed in finally)
    env = {**os.environ, "HF_HUB_OFFLINE": "1"}
    proc = subprocess.Popen(
        [str(BIN / "gstvla-serve"), f"--config_path={tmp / 'server.yaml'}"],
        env=env,
        stdout=log,
        stderr=subprocess.STDOUT,
    )
    try:
        yield port, feats, action, tmp / "server.log", proc
    finally:
        proc.terminate()
        proc.wait(timeout=30)
        log.close()


def connect(port, feats, action, log: Path, proc, timeout_s: float = 240.0):
    """A RemoteClient admitted to the served deployment (waits while the server loads and warms up)."""
    from lerobot.inference import RemoteInferenceConfig
    from lerobot.remote_inference import RemoteClient

    cfg = RemoteInferenceConfig(
        endpoint=f"tcp/127.0.0.1:{port}", deployment=DEPLOYMENT, semantics=SEMANTICS, chunk_merge="append"
    )
    deadline, last = time.monotonic() + timeout_s, None
    while time.monotonic() < deadline and proc.poll() is None:
        try:
            client = RemoteClient.connect(cfg)
            client.admit(
                features=feats, action_feature=action, semantics=SEMANTICS, action_interval=0.1, mode="chunk"
            )
            return client
        except Exception as e:  # the server is still loading: no queryable yet
            last = e
            time.sleep(2.0)
    raise AssertionError(
        f"no server answered (exit code {proc.poll()}) ({last}); server log:\n{log.read_text()[-3000:]}"
    )


def request(client, values: dict):
    from lerobot_gstvla.bench.remote import chunk_request

    return chunk_request(client, values, TASKS[0])


def observation(rng) -> dict:
    depth = np.full((1, SIZE, SIZE), 0.8, np.float32)
    depth[:, 20:30, 20:30] = 0.7
    return {
        "observation.images.front": rng.integers(0, 255, (SIZE, SIZE, 3), dtype=np.uint8),
        "observation.images.front_depth": depth,
        "observation.intrinsics.front": K.copy(),
        "observation.state": rng.standard_normal(STATE_DIM).astype(np.float32),
    }


def test_client_gets_chunks_and_a_malformed_observation_is_rejected_while_serving_goes_on(server):
    port, feats, action, log, proc = server
    rng = np.random.default_rng(0)
    client = connect(port, feats, action, log, proc)
    try:
        chunk = client.infer(request(client, observation(rng)))
        actions = torch.as_tensor(chunk.canonical_actions)
        assert (
            actions.shape == (5, ACTION_DIM) and torch.isfinite(actions).all()
        )  # n_action_steps = 5 per chunk

        bad = observation(rng)
        bad["observation.images.front_depth"] = np.zeros((1, SIZE, SIZE // 2), np.float32)  # wrong shape
        with pytest.raises(Exception, match="observation.images.front_depth"):
            client.infer(request(client, bad))

        again = torch.as_tensor(client.infer(request(client, observation(rng))).canonical_actions)
        assert again.shape == (5, ACTION_DIM) and torch.isfinite(again).all()
    finally:
        client.close()


def rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    raise AssertionError("no VmRSS")


def test_the_server_survives_a_misbehaving_client_and_serves_the_next_good_request(server):
    """A malformed message, an image of the wrong shape, one larger than LeRobot's codec accepts (32 MB)
    and a burst of 50 copies of a request: each is answered or dropped, the server's memory stays bounded,
    and the next good request gets its chunk."""
    port, feats, action, log, proc = server
    rng = np.random.default_rng(1)
    client = connect(port, feats, action, log, proc)
    payloads: list[tuple[str, bytes]] = []
    publish = client.transport.publish

    def recording(key, payload):  # keep a valid request's bytes for the burst
        payloads.append((key, payload))
        return publish(key, payload)

    try:
        good = lambda: torch.as_tensor(client.infer(request(client, observation(rng))).canonical_actions)  # noqa: E731
        assert good().shape == (5, ACTION_DIM)
        before = rss_mb(proc.pid)
        key = client._key + "/obs"  # the server's observation key of this session
        publish(key, b"\x93not a message")  # malformed: not LeRobot's envelope
        # (a request published within a few ms of it can go unanswered, LeRobot's server loop: wait a moment)
        time.sleep(1.0)
        assert good().shape == (5, ACTION_DIM)
        assert "Rejected malformed inference envelope" in log.read_text()

        wrong = observation(rng)
        wrong["observation.images.front"] = np.zeros((SIZE * 2, SIZE, 3), np.uint8)
        with pytest.raises(Exception, match="observation.images.front|shape"):
            client.infer(request(client, wrong))
        huge = observation(rng)
        huge["observation.images.front"] = np.zeros((3500, 3500, 3), np.uint8)  # 36.8 MB raw
        with pytest.raises(Exception):  # noqa: B017  (refused by the client's or the server's codec bound)
            client.infer(request(client, huge))
        assert good().shape == (5, ACTION_DIM)

        client.transport.publish = recording
        good()
        client.transport.publish = publish
        burst_key, burst = payloads[-1]
        for _ in range(50):
            publish(burst_key, burst)
        time.sleep(2.0)
        again = good()
        assert again.shape == (5, ACTION_DIM) and torch.isfinite(again).all()
        assert proc.poll() is None and rss_mb(proc.pid) - before < 300, (before, rss_mb(proc.pid))
    finally:
        client.close()
