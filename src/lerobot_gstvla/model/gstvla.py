"""GSTVLAModel: the whole of GST-VLA (docs/method.md §1-7) composed from its parts.

    RGB -> frozen semantic encoder -> F_sem;  depth from the input or the frozen depth expert -> D
    (F_sem, D, K) -> GST -> T_raw, Z_spatial, Gaussian field -> L_depth (rendered vs target depth)
    Z_spatial -> Psi -> LM([Z~; instruction; e_s; DA-CoT; action queries], cross-attn to T_raw) -> L_CoT, H_vlm, L_action
    action expert(noisy chunk, t, e_s | H_vlm, L_action) -> L_flow
    L = w_flow L_flow + w_cot L_CoT + w_depth L_depth (+ the MoE load-balancing term)

With several cameras (docs/method.md §9) the images, depth and K of each frame's cameras are stacked
in dim 1 ((B, V, 3, H, W)); the encoders and the GST's lifting run on the B V views, the GST's tokens
and the reasoning's inputs are per frame (B), and L_depth is taken on every camera in its own frame.

At inference the DA-CoT is generated with a KV cache, the action queries give L_action, and 10
Euler steps integrate the flow. ``sample_actions`` can record how long each phase took.
"""

from __future__ import annotations

import functools
import time
from dataclasses import dataclass

import torch
from torch import Tensor, nn
from torch.profiler import record_function

from lerobot_gstvla.model.action_expert import FlowMatchingActionExpert
from lerobot_gstvla.model.config import GSTVLAModelConfig
from lerobot_gstvla.model.encoders import FrozenFeatureCache, build_depth_expert, build_semantic_encoder
from lerobot_gstvla.model.geometry import shift_views
from lerobot_gstvla.model.gst import GaussianSpatialTokenizer, GSTOutput
from lerobot_gstvla.model.reasoning import ReasoningCore, ReasoningInputs, ReasoningOutput
from lerobot_gstvla.model.render import depth_render_loss, draw_rays

LOSS_KEYS = ("loss", "flow_loss", "cot_loss", "depth_loss", "load_balance")
# Parameter roles that train in each stage (the stage table of docs/design.md); "encoder" never trains.
# Options on top (GSTVLAConfig): stage2_train_lm_base adds lm_base to stage 2, stage3_lm_lora_only removes
# it from stage 3.
STAGE_ROLES = {
    1: frozenset({"gst", "projector_base", "expert", "embeddings"}),
    2: frozenset({"gst", "projector_lora", "lm_lora", "cot_cross_attention", "expert", "embeddings"}),
    3: frozenset(
        {
            "gst",
            "projector_base",
            "projector_lora",
            "lm_lora",
            "cot_cross_attention",
            "expert",
            "embeddings",
            "lm_base",
        }
    ),
}


@dataclass
class ModelInputs:
    """One batch as the model sees it (the policy's processors produce it)."""

    images: Tensor  # (B, 3, H, W) float in [0, 1], H = W = encoder.image_size; (B, V, 3, H, W) for V cameras
    intrinsics: Tensor  # (B, 3, 3) K of that image; (B, V, 3, 3)
    state: Tensor  # (B, S) normalised proprioception
    instruction_ids: Tensor  # (B, Li) long
    instruction_mask: Tensor  # (B, Li) bool
    depth: Tensor | None = None  # (B, 1, H, W) metres ((B, V, 1, H, W)); None -> the depth expert
    camera_poses: Tensor | None = None  # (B, V, 4, 4) reference_from_camera; None: each camera's own frame
    cot_ids: Tensor | None = None  # (B, Lc) DA-CoT target tokens (training)
    cot_mask: Tensor | None = None  # (B, Lc) bool
    actions: Tensor | None = None  # (B, T, A) normalised targets (training)
    action_is_pad: Tensor | None = None  # (B, T) bool
    frame_ids: Tensor | None = None  # (B,) dataset frame indices: keys of the frozen-feature cache (training)


@dataclass
class Perception:
    semantic: Tensor  # (B V, N_p, C) frozen patch features, per camera
    depth: Tensor  # (B V, 1, H, W) metres used for the tokens, per camera
    gst: GSTOutput  # tokens per frame (B), the field per camera (B V)
    views: int = 1  # V, the cameras of each frame
    intrinsics: Tensor | None = None  # (B V, 3, 3) K of each camera's depth

    @property
    def reference_depth(self) -> Tensor:
        """(B, 1, H, W) the first camera's depth: the DA-CoT's frame."""
        return self.depth[:: self.views]


@dataclass
class ActionSample:
    actions: Tensor  # (B, chunk, A) normalised
    reasoning: ReasoningOutput  # cot_text / cot_ids when the CoT is on
    perception: Perception


class GSTVLAModel(nn.Module):
    def __init__(self, cfg: GSTVLAModelConfig, tokenizer=None):
        super().__init__()
        self.cfg = cfg
        self.semantic_encoder = build_semantic_encoder(cfg.encoder)  # frozen
        self.depth_expert = build_depth_expert(cfg.encoder)  # frozen, or None (depth from the input)
        size = cfg.encoder.image_size
        grid = self.semantic_encoder.grid_size(size, size)
        C = self.semantic_encoder.feature_dim
        self.gst = GaussianSpatialTokenizer(
            cfg.gst, C, grid, self.semantic_encoder.patch_size, num_cameras=cfg.num_cameras
        )
        self.reasoning = ReasoningCore(cfg.reasoning, cfg.gst.token_dim, C, cfg.state_dim, tokenizer)
        self.expert = FlowMatchingActionExpert(
            cfg.expert, cfg.action_dim, cfg.state_dim, self.reasoning.hidden_size
        )
        self.feature_cache: FrozenFeatureCache | None = (
            None  # set by the trainer (GSTVLAConfig.feature_cache_mb)
        )

    @property
    def tokenizer(self):
        return self.reasoning.tokenizer

    def parameter_roles(self) -> dict[str, str]:
        """Role of every parameter (name relative to this module): ``encoder`` (the frozen encoders),
        ``gst``, ``expert``, and the reasoning core's roles (:meth:`ReasoningCore.parameter_roles`)."""
        roles = {f"reasoning.{name}": role for name, role in self.reasoning.parameter_roles().items()}
        by_module = {
            "semantic_encoder": "encoder",
            "depth_expert": "encoder",
            "gst": "gst",
            "expert": "expert",
        }
        for name, _ in self.named_parameters():
            roles.setdefault(name, by_module.get(name.split(".", 1)[0]))
        missing = [name for name, role in roles.items() if role is None]
        if missing:
            raise RuntimeError(f"parameters without a stage role: {missing[:5]}")
        return roles

    # ---- perception --------------------------------------------------------------------------------

    def encode(
        self, images: Tensor, depth: Tensor | None, frame_ids: Tensor | None = None
    ) -> tuple[Tensor, Tensor]:
        """Frozen encoders: patch features (B, N_p, C) and the metric depth (B, 1, H, W) to tokenise.
        With ``frame_ids`` and a feature cache, frames seen before are not encoded again."""
        if depth is None and self.depth_expert is None:
            raise ValueError(
                "no depth in the inputs and encoder.depth_source='observation': give "
                "observation.images.<cam>_depth, or set encoder.depth_source='expert'"
            )
        with torch.no_grad():  # the encoders are frozen constants of the trainable model
            if depth is None:
                run, tag = (lambda im: (self.semantic_encoder(im), self.depth_expert(im))), "semantic+depth"
            else:
                run, tag = (lambda im: (self.semantic_encoder(im),)), "semantic"
            if self.feature_cache is not None and frame_ids is not None:
                out = self.feature_cache(frame_ids, images, run, tag)
            else:
                out = run(images)
            semantic, depth = out if depth is None else (out[0], depth)
        if depth.shape[-2:] != images.shape[-2:]:
            raise ValueError(
                f"depth {tuple(depth.shape[-2:])} and image {tuple(images.shape[-2:])} sizes differ"
            )
        return semantic, depth

    def tokenize(
        self, semantic: Tensor, depth: Tensor, intrinsics: Tensor, poses: Tensor | None = None
    ) -> Perception:
        """The GST on the views' features (B V, N_p, C), depth (B V, 1, H, W) and K (B V, 3, 3), with the
        cameras' reference_from_camera poses (B, V, 4, 4) or None."""
        g = self.spatial_tokens(semantic, depth, intrinsics, poses)
        return Perception(semantic, depth, g, self.cfg.num_cameras, intrinsics)

    def spatial_tokens(self, semantic: Tensor, depth: Tensor, K: Tensor, poses: Tensor | None) -> GSTOutput:
        """The GST, with the camera poses a model that fuses its cameras needs (and no other model takes)."""
        if self.cfg.camera_poses != (poses is not None):
            need = "needs the cameras' poses" if self.cfg.camera_poses else "was built without camera poses"
            raise ValueError(
                f"this model {need} (camera_poses={self.cfg.camera_poses}), got "
                f"{None if poses is None else tuple(poses.shape)}: give ModelInputs.camera_poses (B, V, 4, 4) "
                "exactly when the model fuses its cameras"
            )
        return self.gst(semantic, depth, K, poses)

    def perceive(
        self,
        images: Tensor,
        intrinsics: Tensor,
        depth: Tensor | None,
        frame_ids: Tensor | None = None,
        poses: Tensor | None = None,
    ) -> Perception:
        """Encoders and GST on one batch of frames, in ModelInputs' shapes (one camera or (B, V, ...))."""
        images, depth, intrinsics, frame_ids = self.flat_views(images, depth, intrinsics, frame_ids)
        return self.tokenize(*self.encode(images, depth, frame_ids), intrinsics, poses)

    def flat_views(
        self, images: Tensor, depth: Tensor | None, K: Tensor, frame_ids: Tensor | None = None
    ) -> tuple[Tensor, Tensor | None, Tensor, Tensor | None]:
        """A frame's cameras as consecutive rows: (B, V, ...) -> (B V, ...), and the frame ids of the
        feature cache one per view (id V + camera). One camera's (B, 3, H, W) inputs pass unchanged."""
        V = self.cfg.num_cameras
        if images.dim() == 4 and V == 1:
            return images, depth, K, frame_ids
        if images.dim() != 5 or images.shape[1] != V:
            raise ValueError(f"images {tuple(images.shape)}: this model reads {V} cameras, (B, {V}, 3, H, W)")
        B = images.shape[0]
        ids = (
            None
            if frame_ids is None
            else (frame_ids.reshape(B, 1) * V + torch.arange(V, device=frame_ids.device))
        )
        return (
            images.flatten(0, 1),
            None if depth is None else depth.flatten(0, 1),
            K.flatten(0, 1),
            None if ids is None else ids.reshape(-1),
        )

    def frame_semantic(self, semantic: Tensor) -> Tensor:
        """Per-view patch features (B V, N_p, C) as one context per frame (B, V N_p, C) (Psi's)."""
        V = self.cfg.num_cameras
        return semantic if V == 1 else semantic.reshape(semantic.shape[0] // V, -1, semantic.shape[-1])

    # ---- training ------------------------------------------------------------------------------------

    def forward(self, x: ModelInputs) -> tuple[Tensor, dict[str, Tensor]]:
        """Composite loss and its terms (each a scalar tensor; the keys of LOSS_KEYS, always all of them).

        L_depth is taken on every frame. A frame whose whole action chunk is padding (a depth-only RGB-D
        scene of stage 1, which has no robot: NaN state and actions) has nothing for the reasoning or the
        expert to learn, so both run on the other frames only; on those frames nothing changes (L_flow
        already masks padded steps). A batch of scenes only gives L_flow = L_CoT = 0.

        The frozen encoders (and their cache) and every random draw of the step run first, in the order
        they always ran (state dropout, the expert's noise and times, the rays of L_depth); the losses are
        then a pure function of those (:meth:`losses`), compiled with ``loss.compile``."""
        if x.actions is None or x.action_is_pad is None:
            raise ValueError("training needs actions and action_is_pad")
        images, depth_in, K, frame_ids = self.augment_views(
            *self.flat_views(x.images, x.depth, x.intrinsics, x.frame_ids)
        )
        # record_function labels: the forward by module in a profile (bench/train.py); free otherwise
        with record_function("gstvla.encode"):
            semantic, depth = self.encode(images, depth_in, frame_ids)
        robot = ~x.action_is_pad.all(dim=1)  # (B,) frames with at least one action target
        rows = None if bool(robot.all()) else robot.nonzero()[:, 0]  # (B_r,) those frames; None: all
        state = self.drop_state(x.state)
        noise = time = None
        if rows is None or rows.numel():
            actions = x.actions if rows is None else x.actions[rows]
            noise = torch.randn_like(actions)  # a_0 (B_r, T, A)
            time = self.expert.sample_time(actions.shape[0], actions.device)  # (B_r,)
        rays = draw_rays(depth, K, self.cfg.render) if self.renders_depth else None
        losses = self.losses
        if self.cfg.loss.compile and rows is None:  # a batch with scene frames runs eagerly: rare shapes
            losses = functools.partial(_compiled_losses(), self)
            for t in (x.instruction_ids, x.instruction_mask, x.cot_ids, x.cot_mask):
                if t is not None:  # padded to each batch's longest text: one graph for every length
                    torch._dynamo.maybe_mark_dynamic(t, 1)
        return losses(semantic, depth, K, x, state, noise, time, rays, rows)

    @property
    def renders_depth(self) -> bool:
        """Whether the loss has an L_depth term: Gaussians to render and a non-zero weight."""
        return self.gst.has_gaussians and self.cfg.loss.depth_weight > 0

    def losses(
        self,
        semantic: Tensor,
        depth: Tensor,
        K: Tensor,
        x: ModelInputs,
        state: Tensor,
        noise: Tensor | None,
        time: Tensor | None,
        rays: Tensor | None,
        rows: Tensor | None,
    ) -> tuple[Tensor, dict[str, Tensor]]:
        """The composite loss from the frozen features (B, N_p, C), the depth (B, 1, H, W) and K of the
        views, the (dropped-out) state (B, S), the expert's noise (B_r, T, A) and times (B_r,) (None: no
        frame has an action target), the rays of L_depth (B, R) and the frames with an action target
        (``rows`` (B_r,), None: all)."""
        w = self.cfg.loss
        with record_function("gstvla.gst"):
            g = self.spatial_tokens(semantic, depth, K, x.camera_poses)
        semantic = self.frame_semantic(semantic)
        zero = g.pooled.new_zeros(())
        use_cot = self.cfg.trains_cot and x.cot_ids is not None
        flow = cot = balance = balance_loss = zero
        if noise is not None:

            def pick(t: Tensor | None) -> Tensor | None:
                return t if t is None or rows is None else t[rows]

            with record_function("gstvla.reasoning"):
                r = self.reasoning(
                    ReasoningInputs(
                        pooled=pick(g.pooled),
                        semantic=pick(semantic),
                        raw_tokens=pick(g.raw_tokens),
                        raw_mask=pick(g.raw_mask),
                        instruction_ids=pick(x.instruction_ids),
                        instruction_mask=pick(x.instruction_mask),
                        state=pick(state),
                        cot_ids=pick(x.cot_ids) if use_cot else None,
                        cot_mask=pick(x.cot_mask) if use_cot else None,
                    )
                )
            with record_function("gstvla.expert"):
                flow, aux = self.expert.loss(
                    pick(x.actions),
                    pick(x.action_is_pad),
                    pick(state),
                    r.hidden,
                    r.hidden_mask,
                    r.action_tokens,
                    noise=noise,
                    time=time,
                )
            balance, balance_loss = aux["load_balance"], aux["load_balance_loss"]
            cot = r.cot_loss if use_cot else zero
        depth_loss = zero
        if self.renders_depth:
            with record_function("gstvla.render_loss"):
                depth_loss, _ = depth_render_loss(g.field, depth, K, self.cfg.render, rays=rays)
        total = w.flow_weight * flow + w.cot_weight * cot + w.depth_weight * depth_loss + balance_loss
        terms = {
            "loss": total,
            "flow_loss": flow,
            "cot_loss": cot,
            "depth_loss": depth_loss,
            "load_balance": balance,
        }
        return total, terms

    def augment_views(
        self, images: Tensor, depth: Tensor | None, K: Tensor, frame_ids: Tensor | None
    ) -> tuple[Tensor, Tensor | None, Tensor, Tensor | None]:
        """``loss.random_shift``: in training, the images, depth and K of each view (B V, ...) shifted
        together by a random whole number of pixels (geometry.shift_views), with no frame ids for the
        feature cache (a shifted image has other features); the inputs themselves otherwise."""
        s = self.cfg.loss.random_shift
        if not self.training or s <= 0:
            return images, depth, K, frame_ids
        if depth is None:  # the depth expert would give the repeated border pixels a depth of their own
            raise ValueError(
                "loss.random_shift needs the depth from the observation (encoder.depth_source='observation'): "
                "the border it shifts in has no measured depth; set --policy.loss.random_shift=0"
            )
        shifts = torch.randint(-s, s + 1, (images.shape[0], 2), device=images.device)
        images, depth, K = shift_views(images, depth, K, shifts)
        return images, depth, K, None

    def drop_state(self, state: Tensor) -> Tensor:
        """``loss.state_dropout``: in training, each frame's state is zeroed with that probability (one
        draw per frame, the same for the reasoning and the expert); the state itself otherwise."""
        p = self.cfg.loss.state_dropout
        if not self.training or p <= 0:
            return state
        keep = torch.rand(state.shape[0], device=state.device) >= p
        return state * keep.view(-1, *([1] * (state.dim() - 1))).to(state.dtype)

    # ---- inference -------------------------------------------------------------------------------

    @torch.no_grad()
    def sample_actions(
        self,
        x: ModelInputs,
        noise: Tensor | None = None,
        generate_cot: bool = True,
        timings: dict[str, float] | None = None,
        integrate=None,
    ) -> ActionSample:
        """An action chunk (B, chunk, A); with ``timings`` given, fills it with milliseconds per phase:
        encode (frozen encoders), gst, cot (DA-CoT generation + action queries), ode (Euler steps).
        ``integrate`` replaces the expert's Euler loop (FlowMatchingActionExpert.sample)."""
        clock = _Clock(timings, x.images.device)
        images, depth, K, _ = self.flat_views(x.images, x.depth, x.intrinsics)
        semantic, depth = self.encode(images, depth)
        clock.lap("encode")
        p = self.tokenize(semantic, depth, K, x.camera_poses)
        clock.lap("gst")
        g = p.gst
        max_new = None if generate_cot else 0
        r = self.reasoning.generate(
            ReasoningInputs(
                pooled=g.pooled,
                semantic=self.frame_semantic(p.semantic),
                raw_tokens=g.raw_tokens,
                raw_mask=g.raw_mask,
                instruction_ids=x.instruction_ids,
                instruction_mask=x.instruction_mask,
                state=x.state,
            ),
            max_new_tokens=max_new,
        )
        clock.lap("cot")
        actions = self.expert.sample(
            x.state, r.hidden, r.hidden_mask, r.action_tokens, noise=noise, integrate=integrate
        )
        clock.lap("ode")
        return ActionSample(actions, r, p)


@functools.cache
def _compiled_losses():
    """:meth:`GSTVLAModel.losses` through torch.compile (``loss.compile``), built once per process; its
    graphs are guarded on the model they were traced with."""
    return torch.compile(GSTVLAModel.losses)


class _Clock:
    """Accumulates wall-clock milliseconds per phase into ``out`` (no-op when out is None)."""

    def __init__(self, out: dict[str, float] | None, device: torch.device):
        self.out, self.device = out, device
        self.t = time.perf_counter()

    def lap(self, name: str) -> None:
        if self.out is None:
            return
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)
        now = time.perf_counter()
        self.out[name] = self.out.get(name, 0.0) + 1e3 * (now - self.t)
        self.t = now
