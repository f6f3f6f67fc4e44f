"""``gstvla-serve``: serve a GST-VLA checkpoint to remote robot clients with LeRobot's policy server.

Same configuration (``lerobot.remote_inference.ServerConfig``: deployment, model, features, execution,
zenoh), same protocol and transport as ``lerobot-policy-server``; a client connects with LeRobot's
``RemoteClient`` or ``lerobot-rollout --inference.type=remote``. One thing differs: LeRobot warms a
deployment up on all-zero observations, and an all-zero intrinsic matrix has no inverse, so GST-VLA
cannot back-project it. This command loads the deployment with LeRobot's ``load_deployment`` and its
warm-up turned off, then warms up ``execution.warmup_calls`` times on a geometrically valid observation
(grey image, a fronto-parallel plane 1 m away, a 53-degree pinhole camera, zero state) and resets.

A robot's depth camera crosses LeRobot's remote rollout packed into an RGB image
(``observation.images.<cam>_depth_packed``, ``--robot.type=so101_follower_packed_depth``); the policy's processor
unpacks it exactly, and a client asking for a lossy image encoding is refused at admission.

    gstvla-serve --config_path=server.yaml     # the YAML of lerobot-policy-server
"""

import logging
import signal

import numpy as np

from lerobot_gstvla.data.depth import pack_depth
from lerobot_gstvla.keys import OBS_INTRINSICS, CameraKeys

WARMUP_DEPTH_M = 1.0  # the warm-up plane's distance


def warmup_values(features) -> dict[str, np.ndarray]:
    """A valid observation for each served feature: grey RGB, a plane at WARMUP_DEPTH_M (packed for a
    ``<cam>_depth_packed`` feature), a pinhole K whose focal length is the image width (a 53-degree field
    of view), zeros elsewhere."""
    sizes = {}
    for f in features:  # observation.images.front, observation.images.front_depth -> front
        if CameraKeys.is_packed_depth(f.name):
            sizes.setdefault(CameraKeys.camera_of(f.name), f.shape[:2])
        elif f.kind == "rgb" and not CameraKeys.is_depth(f.name):
            sizes[CameraKeys.camera_of(f.name)] = f.shape[:2]
        elif CameraKeys.is_depth(f.name) and len(f.shape) == 3:
            sizes.setdefault(CameraKeys.camera_of(f.name), f.shape[1:])
    values = {}
    for f in features:
        cam = CameraKeys.camera_of(f.name)
        if CameraKeys.is_packed_depth(f.name):
            values[f.name] = pack_depth(np.full(f.shape[:2], WARMUP_DEPTH_M, dtype=np.float32))
        elif CameraKeys.is_depth(f.name):
            values[f.name] = np.full(f.shape, WARMUP_DEPTH_M, dtype=f.dtype)
        elif f.kind == "rgb":
            values[f.name] = np.full(f.shape, 128, dtype=np.uint8)
        elif f.name.startswith(f"{OBS_INTRINSICS}.") and cam in sizes:
            h, w = sizes[cam]
            values[f.name] = np.array([[w, 0, w / 2], [0, w, h / 2], [0, 0, 1]], dtype=f.dtype)
        else:
            values[f.name] = np.zeros(f.shape, dtype=f.dtype)
    return values


def load_deployment(cfg):
    """LeRobot's ``load_deployment`` without its all-zero warm-up, then a geometric warm-up."""
    from lerobot.inference import ObservationSnapshot
    from lerobot.remote_inference import load_deployment as lerobot_load_deployment

    calls = cfg.execution.warmup_calls
    cfg.execution.warmup_calls = 0  # validated >= 1 at parse time; restored below
    try:
        runner, identity = lerobot_load_deployment(cfg)
    finally:
        cfg.execution.warmup_calls = calls
    warmup = ObservationSnapshot(warmup_values(cfg.features), 0.0, "warmup", observation_id="warmup")
    try:
        for mode in runner.capabilities.modes:
            for _ in range(calls):
                runner.predict(warmup, mode=mode)
    finally:
        runner.reset(full=True)
    return runner, identity


def lossless_session_worker():
    """LeRobot's ``SessionWorker`` that also refuses, at admission, a client sending its images with a
    lossy encoding while a served feature is a packed depth map: JPEG would change the depth's bytes."""
    from lerobot.remote_inference import SessionWorker
    from lerobot.transport.protocol import ErrorCode, ProtocolError

    class LosslessDepthSessionWorker(SessionWorker):
        def _validate_open(self, body):
            super()._validate_open(body)
            packed = [f.name for f in self.runner.capabilities.features if CameraKeys.is_packed_depth(f.name)]
            if packed and body.get("encoding") != "raw":
                raise ProtocolError(
                    ErrorCode.UNSUPPORTED,
                    f"{packed[0]} carries depth in the bytes of an RGB image, which "
                    f"--inference.encoding={body.get('encoding')} would change: run the robot with "
                    "--inference.encoding=raw",
                )

    return LosslessDepthSessionWorker


def serve(cfg) -> None:
    from lerobot.remote_inference import PolicyServer
    from lerobot.transport import ZenohTransport
    from lerobot.utils.utils import init_logging

    init_logging(console_level=cfg.log_level)
    log = logging.getLogger("gstvla-serve")
    log.info("loading %s from %s on %s", cfg.deployment, cfg.model.repo_or_path, cfg.model.device)
    runner, identity = load_deployment(cfg)
    worker = lossless_session_worker()(
        runner,
        deployment=cfg.deployment,
        artifact_identity=identity,
        semantics=cfg.semantics,
        action_deadline_s=cfg.execution.action_deadline_s,
        idle_timeout_s=cfg.execution.idle_timeout_s,
        language_deadline_s=cfg.language.deadline_s,
        max_input_chars=cfg.language.max_input_chars,
        max_output_chars=cfg.language.max_output_chars,
    )
    server = PolicyServer(worker, ZenohTransport(cfg.zenoh))
    log.info("warmed up; serving %s on %s", cfg.deployment, cfg.zenoh.listen_endpoints)
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda signum, _: server.stop(reason=signal.Signals(signum).name))
    server.serve()


def main() -> None:
    from lerobot.configs import parser
    from lerobot.remote_inference import ServerConfig
    from lerobot.utils.import_utils import register_third_party_plugins

    def run(cfg: ServerConfig) -> None:
        serve(cfg)

    register_third_party_plugins()
    parser.wrap()(run)()  # LeRobot's CLI: --config_path=server.yaml and --field=value overrides


if __name__ == "__main__":
    main()
