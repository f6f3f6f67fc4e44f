"""GSTVLAPolicy: LeRobot's policy interface around :class:`GSTVLAModel`.

Batch -> model inputs, the three-stage freezing of the stage table (README), optimizer
parameter groups, checkpoints without the frozen pretrained encoders, the model dtype
(``--policy.dtype``), LeRobot's action-chunk queue (with optional temporal ensembling) and real-time
chunking (LeRobot's RTC guidance wrapped around the expert's flow). No maths here.
"""

from __future__ import annotations

import json
import logging
import math
from collections import deque
from pathlib import Path

import torch
from lerobot.policies.common.flow_matching import FlowConvention, euler_integrate
from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot.policies.rtc.modeling_rtc import RTCProcessor
from lerobot.utils.constants import ACTION, OBS_LANGUAGE_ATTENTION_MASK, OBS_LANGUAGE_TOKENS, OBS_STATE
from lerobot.utils.device_utils import resolve_safetensors_device
from torch import Tensor, nn

from lerobot_gstvla.dacot.confidence import depth_agreement
from lerobot_gstvla.dacot.schema import ParseResult, parse
from lerobot_gstvla.keys import FRAME_ACTION_IS_PAD, OBS_DACOT_MASK, OBS_DACOT_TOKENS, CameraKeys
from lerobot_gstvla.model.encoders import FrozenFeatureCache
from lerobot_gstvla.model.ensembling import TemporalEnsembler
from lerobot_gstvla.model.geometry import reference_from_cameras
from lerobot_gstvla.model.gstvla import LOSS_KEYS, STAGE_ROLES, GSTVLAModel, ModelInputs, Perception
from lerobot_gstvla.policy.checks import check_served_features
from lerobot_gstvla.policy.configuration_gstvla import ARCHITECTURE_FILE, POLICY_TYPE, GSTVLAConfig
from lerobot_gstvla.policy.model_card import install_model_card_hook

# Optimizer groups (all at the stage learning rate; named so logs and checkpoints say what is what).
OPTIM_GROUPS = {
    "lora": ("projector_lora", "lm_lora"),
    "heads": ("gst", "projector_base", "cot_cross_attention", "embeddings"),
    "expert": ("expert",),
    "lm_base": ("lm_base",),
}


def _idx(mask: Tensor) -> list[int]:
    return [int(i) for i in torch.nonzero(mask).flatten().tolist()]


class GSTVLAPolicy(PreTrainedPolicy):
    config_class = GSTVLAConfig
    name = POLICY_TYPE

    def __init__(self, config: GSTVLAConfig, **kwargs):
        super().__init__(config)
        config.validate_features()
        self.config = config
        self.model = GSTVLAModel(config.model_config())
        if config.dtype is not None:
            self.model.to(config.dtype)
        if config.feature_cache_mb > 0:
            self.model.feature_cache = FrozenFeatureCache(config.feature_cache_mb * 2**20)
        self.apply_stage()
        # the cameras read and whether they are fused: fixed by the input features, read every inference
        self._cameras = [CameraKeys(c) for c in config.camera_names]
        self._fuses_cameras = config.fuses_cameras
        self.last_cot: list[str] = []
        # The last inference's depth map and K, kept for last_cot_confidence (computed only when read).
        self._last_view: tuple[Tensor, Tensor] | None = None
        self._last_parsed: list[ParseResult] | None = None
        self._last_scores: list[tuple[float, float]] | None = None
        self._rollout = -1  # reset() counts rollouts: the cot_log's key, with the batch row
        self.init_rtc_processor()
        self.reset()

    # ---- stages and optimisation -----------------------------------------------------------------

    def parameter_roles(self) -> dict[str, tuple[str, nn.Parameter]]:
        """name -> (role, parameter) for every parameter; the roles are the model's own
        (:meth:`GSTVLAModel.parameter_roles`, the stage table's names plus 'encoder')."""
        roles = self.model.parameter_roles()
        return {f"model.{name}": (roles[name], p) for name, p in self.model.named_parameters()}

    def apply_stage(self) -> None:
        """requires_grad per the stage table of docs/design.md; names and shapes are the same in every stage."""
        trainable = set(STAGE_ROLES[self.config.stage])
        if self.config.stage == 2 and self.config.lm_base_trains_in_stage2:
            trainable.add("lm_base")  # a random LM (stage2_train_lm_base)
        if self.config.stage == 3 and self.config.stage3_lm_lora_only:
            trainable.discard("lm_base")
        for role, p in self.parameter_roles().values():
            p.requires_grad_(role in trainable)

    def get_optim_params(self) -> list[dict]:
        roles = self.parameter_roles().values()
        groups = []
        for group, members in OPTIM_GROUPS.items():
            params = [p for role, p in roles if role in members and p.requires_grad]
            if params:
                groups.append({"params": params, "lr": self.config.stage_lr, "name": group})
        return groups

    # ---- checkpoints -------------------------------------------------------------------------------

    def reloadable_prefixes(self) -> tuple[str, ...]:
        """Frozen encoders whose weights come from a fixed pretrained source (the Hub by name, or the
        EfficientNet wheel) and are rebuilt at construction: they are not written to checkpoints, so a
        checkpoint holds only what training can change (no multi-GB copy of a frozen backbone per save)."""
        enc = self.config.encoder
        out = []
        if not enc.semantic_random_init:
            out.append("model.semantic_encoder.")
        if self.model.depth_expert is not None and not enc.depth_random_init:
            out.append("model.depth_expert.")
        return tuple(out)

    def _save_pretrained(self, save_directory: Path) -> None:
        """LeRobot's save (it gathers the weights, also under FSDP) without the reloadable encoders."""
        skip = self.reloadable_prefixes()

        def drop_reloadable(module, state, prefix, local_metadata):
            for key in [k for k in state if k.removeprefix(prefix).startswith(skip)]:
                del state[key]

        hook = self.register_state_dict_post_hook(drop_reloadable)
        try:
            super()._save_pretrained(save_directory)
        finally:
            hook.remove()
        (Path(save_directory) / ARCHITECTURE_FILE).write_text(
            json.dumps(self.config.architecture(), indent=2) + "\n"
        )

    @classmethod
    def from_pretrained(cls, pretrained_name_or_path, *, config: GSTVLAConfig | None = None, **kwargs):
        """LeRobot's loader; the config is read by GSTVLAConfig.from_pretrained, which names a broken
        ``config.json`` in its error."""
        if config is None:
            hub = (
                "force_download",
                "resume_download",
                "proxies",
                "token",
                "cache_dir",
                "local_files_only",
                "revision",
            )
            config = GSTVLAConfig.from_pretrained(
                pretrained_name_or_path,
                **{k: kwargs[k] for k in hub if k in kwargs},
                trust_remote_code=bool(kwargs.get("trust_remote_code")),
            )
        return super().from_pretrained(pretrained_name_or_path, config=config, **kwargs)

    @classmethod
    def _load_checkpoint(cls, model: GSTVLAPolicy, checkpoint, map_location: str, strict: bool):
        """Strict about everything the checkpoint must hold (LeRobot's default only warns). A tied weight
        (the LM's embedding and output head) is stored once and counts as loaded under either name."""
        files = ", ".join(map(str, checkpoint.files))
        try:
            state = checkpoint.load_state_dict(device=resolve_safetensors_device(map_location))
        except Exception as err:  # noqa: BLE001  (safetensors raises several types; name the file)
            raise RuntimeError(
                f"{files} cannot be read ({type(err).__name__}: {err}): truncated or not a "
                "safetensors file; download or save the checkpoint again"
            ) from err
        cls._check_architecture(model, Path(str(checkpoint.files[0])).parent)
        broken = [k for k, t in state.items() if t.is_floating_point() and not torch.isfinite(t).all()]
        if broken:
            raise RuntimeError(
                f"{files}: non-finite values in {broken[:8]} ({len(broken)} tensors); the checkpoint "
                "was saved after a diverged step: use an earlier one"
            )
        _, unexpected = model.load_state_dict(state, strict=False)
        storage = {name: t.untyped_storage().data_ptr() for name, t in model.state_dict().items()}
        loaded = {storage[k] for k in state if k in storage}
        missing = [
            k
            for k, ptr in storage.items()
            if ptr not in loaded and not k.startswith(model.reloadable_prefixes())
        ]
        if missing or unexpected:
            raise RuntimeError(
                f"{', '.join(map(str, checkpoint.files))} does not match this GSTVLAConfig: missing {missing[:8]} "
                f"({len(missing)}), unexpected {unexpected[:8]} ({len(unexpected)}); was it saved with other "
                "config values?"
            )
        return model

    @staticmethod
    def _check_architecture(model: GSTVLAPolicy, folder: Path) -> None:
        """The checkpoint's recorded architecture must equal the config it is loaded into: settings that
        change what the weights compute without changing their shapes (attention heads, token type,
        DA-CoT text format, ...) would otherwise load silently and act differently."""
        path = folder / ARCHITECTURE_FILE
        if not path.is_file():  # checkpoints of versions before the record: loadable, but unchecked
            logging.warning(
                "%s missing: the checkpoint does not record its architecture, so a config that "
                "differs from the one it was trained with cannot be detected; save it again",
                path,
            )
            return
        saved, now = json.loads(path.read_text()), model.config.architecture()
        diff = {
            k: (saved.get(k), now.get(k)) for k in sorted(set(saved) | set(now)) if saved.get(k) != now.get(k)
        }
        if diff:
            lines = "; ".join(f"{k}: checkpoint {a!r}, config {b!r}" for k, (a, b) in list(diff.items())[:8])
            raise ValueError(
                f"{path}: the checkpoint was trained with another architecture ({lines}); drop the "
                "overrides that change it"
            )

    # ---- batch -> model inputs ---------------------------------------------------------------------

    def _require(self, batch: dict, key: str, fix: str) -> Tensor:
        if key not in batch:
            raise KeyError(f"{key} missing from the batch ({fix}); keys: {sorted(batch)}")
        return batch[key]

    def _views(self, batch: dict[str, Tensor]) -> tuple[Tensor, Tensor, Tensor | None, Tensor | None]:
        """Images, K and depth of the policy's cameras ((B, ...) for one camera, (B, V, ...) stacked for
        several), and the cameras' reference_from_camera poses (B, V, 4, 4) when the policy fuses them."""
        cams = self._cameras
        images = [
            self._require(batch, k.image, f"camera {k.camera!r}, an RGB camera the policy reads")
            for k in cams
        ]
        Ks = [self._require(batch, k.intrinsics, "run the gstvla preprocessor") for k in cams]
        # with encoder.depth_source=expert the depth expert's prediction, even where the data has depth
        observed = self.config.encoder.depth_source == "observation"
        depth = [batch.get(k.depth) for k in cams] if observed else None
        if depth is not None and any(d is None for d in depth):
            missing = [k.depth for k, d in zip(cams, depth, strict=True) if d is None]
            raise KeyError(
                f"{missing[0]} missing from the batch (run the gstvla preprocessor); keys: {sorted(batch)}"
            )
        poses = None
        if self._fuses_cameras:
            world = torch.stack(
                [
                    self._require(batch, k.pose, "the camera's pose, run the gstvla preprocessor")
                    for k in cams
                ],
                1,
            )
            poses = reference_from_cameras(world.float())
        if len(cams) == 1:
            return images[0], Ks[0], None if depth is None else depth[0], poses
        return (
            torch.stack(images, 1),
            torch.stack(Ks, 1),
            None if depth is None else torch.stack(depth, 1),
            poses,
        )

    @torch.no_grad()
    def perceive(self, batch: dict[str, Tensor]) -> Perception:
        """The frozen encoders and the GST on a preprocessed batch (every camera of the policy): the
        tokens, and per camera the depth, K and Gaussian field (gstvla-visualize, -analyze, -probe)."""
        images, K, depth, poses = self._views(batch)
        return self.model.perceive(images, K, depth, poses=poses)

    def _inputs(self, batch: dict[str, Tensor], training: bool) -> ModelInputs:
        images, K, depth, poses = self._views(batch)
        x = ModelInputs(
            images=images,
            intrinsics=K,
            state=self._require(batch, OBS_STATE, "proprioception"),
            instruction_ids=self._require(
                batch, OBS_LANGUAGE_TOKENS, "run the gstvla preprocessor on a batch with 'task'"
            ),
            instruction_mask=self._require(batch, OBS_LANGUAGE_ATTENTION_MASK, "run the gstvla preprocessor"),
            depth=depth,
            camera_poses=poses,
        )
        dtype = self.config.dtype
        if dtype is not None:  # float inputs in the model's dtype; token ids and masks stay as they are
            x.images, x.state = x.images.to(dtype), x.state.to(dtype)
        if training:
            x.actions = self._require(batch, ACTION, "the dataset's actions")
            if dtype is not None:
                x.actions = x.actions.to(dtype)
            x.action_is_pad = batch.get(
                f"{ACTION}_is_pad",
                torch.zeros(x.actions.shape[:2], dtype=torch.bool, device=x.actions.device),
            )
            if FRAME_ACTION_IS_PAD in batch:  # depth-only scene frames: the whole chunk is padding
                no_robot = batch[FRAME_ACTION_IS_PAD].reshape(-1, 1).to(x.action_is_pad.device, torch.bool)
                x.action_is_pad = x.action_is_pad | no_robot
            x.frame_ids = batch.get("index")  # the dataset's frame index: the feature cache's key
            if self.config.trains_cot:
                x.cot_ids = self._require(
                    batch,
                    OBS_DACOT_TOKENS,
                    "stages 2-3 train the DA-CoT: annotate the dataset with gstvla-annotate (observation.dacot), "
                    "or set --policy.reasoning.use_cot=false for the no-DA-CoT ablation",
                )
                x.cot_mask = batch[OBS_DACOT_MASK]
        return x

    # ---- training ----------------------------------------------------------------------------------

    def forward(self, batch: dict[str, Tensor]) -> tuple[Tensor, dict[str, float]]:
        """Composite loss and its terms. A non-finite action target or loss is an error naming the key
        and the frames (episode_index, frame_index): one optimizer step on it would poison every weight."""
        x = self._inputs(batch, training=True)
        pad = x.action_is_pad[..., None] if x.action_is_pad is not None else False
        bad = ~(torch.isfinite(x.actions) | pad)  # padded targets are masked out of the loss
        if bad.any():
            raise ValueError(
                f"{ACTION}: non-finite targets at {self._frames(batch, bad.flatten(1).any(1))}; "
                "clean the dataset (a NaN action reaches every weight in one step)"
            )
        loss, terms = self.model(x)
        if not torch.isfinite(loss):
            broken = [k for k in LOSS_KEYS if not torch.isfinite(terms[k])]
            raise FloatingPointError(
                f"non-finite loss terms {broken} on the batch of frames "
                f"{self._frames(batch, None)}; not stepping the optimizer"
            )
        return loss, {k: float(terms[k].detach()) for k in LOSS_KEYS}

    @staticmethod
    def _frames(batch: dict, rows: Tensor | None) -> list[tuple[int, int]] | str:
        """(episode_index, frame_index) of the rows (all when None), as far as the batch carries them."""
        if "episode_index" not in batch or "frame_index" not in batch:
            return "(no episode_index / frame_index in the batch)" if rows is None else str(_idx(rows))
        ep, fr = batch["episode_index"].reshape(-1), batch["frame_index"].reshape(-1)
        keep = range(len(ep)) if rows is None else _idx(rows)
        return [(int(ep[i]), int(fr[i])) for i in keep]

    # ---- inference ---------------------------------------------------------------------------------

    _action_queue_attrs = ("_action_queue",)  # what LeRobot's drop_queued_actions / count_queued_actions see

    def reset(self) -> None:
        self._rollout += 1
        self._calls = 0
        self._action_queue: deque[Tensor] = deque(maxlen=self.config.n_action_steps)
        coeff = self.config.expert.temporal_ensemble_coeff
        self._ensembler = TemporalEnsembler(coeff, self.config.chunk_size) if coeff is not None else None

    def supports_rtc(self) -> bool:
        """The expert integrates a flow, which LeRobot's real-time chunking guides."""
        return True

    def init_rtc_processor(self) -> None:
        """LeRobot's RTC processor for ``config.rtc_config`` (lerobot-rollout sets it before calling)."""
        rtc = self.config.rtc_config
        self.rtc_processor = RTCProcessor(rtc) if rtc is not None else None

    def chunk_inference_spec(self):
        if self.config.expert.temporal_ensemble_coeff is not None:
            raise ValueError(
                "chunked inference serves whole chunks: set --policy.expert.temporal_ensemble_coeff=null"
            )
        return super().chunk_inference_spec()

    def validate_chunk_input_features(self, features) -> None:
        """What a policy server may feed this policy (:func:`~lerobot_gstvla.policy.checks.check_served_features`)."""
        check_served_features(self.config, features)

    def _rtc_integrator(
        self, inference_delay: int | None, prev_chunk_left_over: Tensor | None, execution_horizon: int | None
    ):
        """LeRobot's guided Euler integration in this expert's convention (t = 0 noise), or None (plain
        Euler) when RTC is off or there is no previous chunk to continue."""
        rtc = self.config.rtc_config
        if rtc is None or not rtc.enabled or prev_chunk_left_over is None:
            return None

        def integrate(field, noise: Tensor, steps: int) -> Tensor:
            return euler_integrate(
                field,
                noise,
                steps,
                convention=FlowConvention.NOISE_AT_ZERO,
                rtc_processor=self.rtc_processor,
                rtc_enabled=True,
                inference_delay=inference_delay,
                prev_chunk_left_over=prev_chunk_left_over.to(noise.dtype),
                execution_horizon=execution_horizon,
            )

        return integrate

    @torch.no_grad()
    def predict_action_chunk(
        self,
        batch: dict[str, Tensor],
        noise: Tensor | None = None,
        timings: dict[str, float] | None = None,
        inference_delay: int | None = None,
        prev_chunk_left_over: Tensor | None = None,
        execution_horizon: int | None = None,
        **kwargs,
    ) -> Tensor:
        """The model's (B, chunk, A) normalised chunk for one observation (no queue, no ensembling).

        With ``config.rtc_config`` set and the unexecuted rest of the previous chunk given
        (``prev_chunk_left_over``, (T', A) or (B, T', A), normalised), the flow is guided so the first
        ``inference_delay`` actions continue it (LeRobot's RTC). The generated DA-CoT of the call is kept in
        ``self.last_cot`` (texts); ``self.last_cot_parsed`` and ``self.last_cot_confidence`` are computed
        from it when read, and with ``config.cot_log`` set every chain is appended to that file with its
        confidence; ``timings`` receives milliseconds per phase."""
        integrate = self._rtc_integrator(inference_delay, prev_chunk_left_over, execution_horizon)
        x = self._inputs(batch, training=False)
        out = self.model.sample_actions(
            x,
            noise=noise,
            generate_cot=self.config.reasoning.use_cot,
            timings=timings,
            integrate=integrate,
        )
        self.last_cot = out.reasoning.cot_text or []
        K0 = x.intrinsics if x.intrinsics.dim() == 3 else x.intrinsics[:, 0]  # the reference camera's
        self._last_view = (out.perception.reference_depth, K0)
        self._last_parsed = self._last_scores = None
        if self.config.cot_log and self.last_cot:
            with open(self.config.cot_log, "a") as f:
                for i, (text, (conf, residual)) in enumerate(
                    zip(self.last_cot, self._cot_scores(), strict=True)
                ):
                    row = {"rollout": self._rollout, "row": i, "call": self._calls, "text": text}
                    row |= {"confidence": conf, "residual_m": None if math.isnan(residual) else residual}
                    f.write(json.dumps(row) + "\n")
        self._calls += 1
        return out.actions.float()

    @property
    def last_cot_parsed(self) -> list[ParseResult]:
        """The last inference's DA-CoT texts parsed (:func:`~lerobot_gstvla.dacot.schema.parse`), one
        per batch row; parsed on the first read after each inference."""
        if self._last_parsed is None:
            self._last_parsed = [parse(t) for t in self.last_cot]
        return self._last_parsed

    @property
    def last_cot_confidence(self) -> list[float]:
        """The run-time confidence of each chain of the last inference
        (:func:`~lerobot_gstvla.dacot.confidence.depth_agreement` of its c1 with the observed depth), one
        per batch row. Computed on the first read after each inference (it parses the chains and copies
        the depth map to the CPU), so an inference that nothing asks it of does not pay for it."""
        return [conf for conf, _ in self._cot_scores()]

    def _cot_scores(self) -> list[tuple[float, float]]:
        """(confidence, residual in metres or NaN) per chain of the last inference, computed once."""
        if self._last_scores is None:
            if self._last_view is None:  # no inference yet
                return []
            depth, K = self._last_view
            depth, K = depth[:, 0].float().cpu().numpy(), K.double().cpu().numpy()
            self._last_scores = [
                depth_agreement(r.record.centroid, depth[i], K[i]) for i, r in enumerate(self.last_cot_parsed)
            ]
        return self._last_scores

    @torch.no_grad()
    def select_action(self, batch: dict[str, Tensor], noise: Tensor | None = None, **kwargs) -> Tensor:
        """(B, A): with temporal ensembling, a new chunk every step, ensembled; otherwise LeRobot's queue
        of ``n_action_steps`` actions per chunk."""
        if self._ensembler is not None:
            return self._ensembler.update(self.predict_action_chunk(batch, noise))
        if not self._action_queue:
            chunk = self.predict_action_chunk(batch, noise)  # (B, chunk, A)
            self._action_queue.extend(chunk.transpose(0, 1)[: self.config.n_action_steps])
        return self._action_queue.popleft()


install_model_card_hook()  # a gstvla config gets GST-VLA's Hub card (policy/model_card.py)
