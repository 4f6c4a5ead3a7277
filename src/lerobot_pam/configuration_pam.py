"""`PamConfig`: every knob of a Proprioceptive Action Model, validated, registered as "pam".

Defaults follow the paper's Table 7 (Push-T image, PAM-DP). Every field is a CLI flag of
`lerobot-train`, e.g. `--policy.num_control_points=12 --policy.sketch_lead=0.125`.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

from lerobot.configs import NormalizationMode, PreTrainedConfig
from lerobot.optim import AdamWConfig, DiffuserSchedulerConfig

from lerobot_pam.seams import draccus_decoding

OBJECTIVES = ("diffusion", "flow")
SAMPLERS_BY_OBJECTIVE = {"diffusion": ("ddim", "ddpm"), "flow": ("euler",)}
ATTENTIONS = ("block_causal", "auxiliary_only", "bidirectional")
PARAMETERIZATIONS = ("arc_length", "time")


@PreTrainedConfig.register_subclass("pam")
@dataclass
class PamConfig(PreTrainedConfig):
    """Configuration of `PamPolicy` (paper Sections 3-4, Appendix B, Table 7).

    Inputs / outputs:
        n_obs_steps: observation steps fed to the encoder (current and previous).
        horizon: predicted action steps H (the chunk starts at the first observation step).
        n_action_steps: actions executed per replan (from the current step).
        drop_n_last_frames: frames at each episode end the training sampler never draws.
        training_fps: the control rate of the training data, recorded when training (None: unknown).
        allow_rate_mismatch: run at another rate than training_fps with a warning instead of an error.

    Sketch (Section 3.2, Appendix A):
        use_sketch: False gives the action-only backbone (no sketch tokens, no sketch loss).
        num_control_points: M, clamped cubic B-spline control points (M >= 4); M - 1 are predicted.
        num_phase_samples: N uniform phase samples of the fit (64 in the paper).
        sketch_parameterization: "arc_length" (PAM) or "time" (the time-indexed ablation).
        sketch_state_key: the robot-configuration feature the sketch describes.
        sketch_exclude_dims: state dimensions left out of the sketch, by index or name; None drops
            every dimension whose name contains "gripper".
        sketch_dataset_root: dataset whose episodes give sketch targets; None uses the dataset
            LeRobot trains on (`config._runtime_dataset_meta`).
        sketch_loss_weight / action_loss_weight: lambda_Z, lambda_A of Eq. 5.

    Ablations (Table 5):
        attention: "block_causal" (PAM), "auxiliary_only" (actions cannot read sketch keys) or
            "bidirectional" (all targets see each other and the whole observation memory).
        shared_time_training: tie the sketch and action noise levels during training.
        sketch_lead: eta of Eq. 6 (0 ties the schedules at inference only).

    Observation encoder (Appendix B.1, vision.py): per camera a ResNet trunk (vision_backbone,
        from scratch unless pretrained_backbone_weights), GroupNorm, spatial softmax with
        spatial_softmax_num_keypoints; resize_shape then crop_shape (random in training when
        crop_is_random). vision_backbone_width (first-stage channels, 64 in torchvision) and
        vision_backbone_stages (residual stages kept, 4 = all) shrink it for CPUs; channels_last
        stores the trunk's activations channels-last. The defaults are the paper's ResNet18.

    Denoiser (Appendix B.1): n_layers / n_heads / dim_model / attention_dropout, adaLN-zero.
    Training: optimizer_* / scheduler_* (Table 7); compile_training torch.compiles the
        denoiser for training steps only (evaluation and deployment run it eagerly).
    Objective / sampling (Appendix B.2): objective "diffusion" (epsilon, 100-step cosine) or
        "flow" (rectified flow, velocity); sampler "ddim" / "ddpm" (diffusion) or "euler" (flow),
        None picks ddim or euler; num_inference_steps K.
    """

    # Inputs / output structure.
    n_obs_steps: int = 2
    horizon: int = 16
    n_action_steps: int = 8
    normalization_mapping: dict[str, NormalizationMode] = field(
        default_factory=lambda: {
            "VISUAL": NormalizationMode.MEAN_STD,
            "STATE": NormalizationMode.MIN_MAX,
            "ENV": NormalizationMode.MIN_MAX,
            "ACTION": NormalizationMode.MIN_MAX,
        }
    )
    drop_n_last_frames: int = 7
    # The training data's fps, recorded at training time (from the dataset); running the checkpoint
    # at another rate (env fps in lerobot-eval, --fps in lerobot-rollout) is an error unless
    # allow_rate_mismatch, which only warns.
    training_fps: float | None = None
    allow_rate_mismatch: bool = False

    # Sketch.
    use_sketch: bool = True
    num_control_points: int = 12
    num_phase_samples: int = 64
    sketch_parameterization: str = "arc_length"
    sketch_state_key: str = "observation.state"
    sketch_exclude_dims: list[str] | None = None
    sketch_state_names: list[str] | None = None  # filled from the dataset's feature names
    sketch_dataset_root: str | None = None
    sketch_loss_weight: float = 0.2
    action_loss_weight: float = 1.0

    # Ablation switches.
    attention: str = "block_causal"
    shared_time_training: bool = False
    sketch_lead: float = 0.125

    # Observation encoder (ResNet18 + spatial softmax per camera, GroupNorm, no download).
    vision_backbone: str = "resnet18"
    pretrained_backbone_weights: str | None = None
    vision_backbone_width: int = 64  # channels of the first residual stage (torchvision: 64)
    vision_backbone_stages: int = 4  # residual stages kept (4: the whole ResNet)
    channels_last: bool = False  # the trunk in channels-last memory format
    use_group_norm: bool = True
    spatial_softmax_num_keypoints: int = 32
    resize_shape: tuple[int, int] | None = None
    crop_shape: tuple[int, int] | None = (84, 84)
    crop_is_random: bool = True
    use_separate_rgb_encoder_per_camera: bool = True

    # Denoiser (Table 7).
    n_layers: int = 8
    n_heads: int = 4
    dim_model: int = 256
    dim_feedforward_multiplier: int = 4
    attention_dropout: float = 0.01

    # Objective, noise schedule and sampler.
    objective: str = "diffusion"
    num_train_timesteps: int = 100
    beta_schedule: str = "squaredcos_cap_v2"
    clip_sample: bool = True
    clip_sample_range: float = 1.0
    sampler: str | None = None
    num_inference_steps: int = 16

    # EMA of the weights (evaluation and checkpoints use it).
    use_ema: bool = True
    ema_power: float = 0.75
    ema_max_decay: float = 0.9999

    # Loss.
    do_mask_loss_for_padding: bool = False

    # Training presets (Table 7).
    optimizer_lr: float = 1e-4
    optimizer_betas: tuple[float, float] = (0.9, 0.95)
    optimizer_eps: float = 1e-8
    optimizer_weight_decay: float = 1e-1
    optimizer_encoder_weight_decay: float = 1e-6
    optimizer_grad_clip_norm: float = 10.0
    scheduler_name: str = "cosine"
    scheduler_warmup_steps: int = 1000
    # torch.compile the denoiser's training forward (inference stays eager). Compiling costs
    # 1.5-3.5 min up front and pays after a few thousand steps (BENCHMARKS.md, "Training throughput").
    compile_training: bool = False
    # With use_amp, the autocast dtype: "bfloat16" or "float16"; None: the device's default (bf16 on a
    # CPU, fp16 on CUDA). lerobot-train reads `dtype` (below) to set accelerate's mixed precision.
    amp_dtype: str | None = None

    # The Hugging Face Hub is not assumed reachable.
    push_to_hub: bool = False

    def __post_init__(self):
        super().__post_init__()
        if self.sampler is None:
            self.sampler = SAMPLERS_BY_OBJECTIVE.get(self.objective, ("ddim",))[0]
        self._validate()

    @property
    def dtype(self) -> str | None:
        """The training precision lerobot-train hands accelerate (it reads a policy's `dtype`): amp_dtype or
        the device's autocast dtype with use_amp; None without, leaving it to accelerate launch's
        --mixed_precision (default fp32). Not a field: it follows use_amp, also when a flag overrides it."""
        from lerobot_pam.precision import training_dtype

        return training_dtype(self.use_amp, self.amp_dtype, self.device)

    def _validate(self) -> None:
        _require(
            self.amp_dtype in (None, "bfloat16", "float16"),
            f"amp_dtype must be bfloat16, float16 or null (the device's autocast dtype), got {self.amp_dtype!r}.",
        )
        _require(self.n_obs_steps >= 1, f"n_obs_steps must be >= 1, got {self.n_obs_steps}.")
        _require(self.horizon >= 1, f"horizon must be >= 1, got {self.horizon}.")
        _require(
            1 <= self.n_action_steps <= self.horizon - self.n_obs_steps + 1,
            f"n_action_steps={self.n_action_steps} must be in [1, horizon - n_obs_steps + 1 = "
            f"{self.horizon - self.n_obs_steps + 1}]: the chunk starts at the first observation step. "
            "Lower --policy.n_action_steps or raise --policy.horizon.",
        )
        _require(
            self.num_control_points >= 4,
            f"num_control_points must be >= 4 for a clamped cubic B-spline, got {self.num_control_points}.",
        )
        _require(
            self.num_phase_samples >= self.num_control_points,
            "num_phase_samples must be >= num_control_points.",
        )
        _require(
            self.sketch_parameterization in PARAMETERIZATIONS,
            f"sketch_parameterization must be one of {PARAMETERIZATIONS}, got {self.sketch_parameterization!r}.",
        )
        _require(0.0 <= self.sketch_lead <= 1.0, f"sketch_lead must lie in [0, 1], got {self.sketch_lead}.")
        _require(
            self.attention in ATTENTIONS, f"attention must be one of {ATTENTIONS}, got {self.attention!r}."
        )
        _require(
            self.objective in OBJECTIVES, f"objective must be one of {OBJECTIVES}, got {self.objective!r}."
        )
        allowed = SAMPLERS_BY_OBJECTIVE[self.objective]
        _require(
            self.sampler in allowed,
            f"sampler {self.sampler!r} does not fit objective {self.objective!r}; use one of {allowed} "
            "(ddpm/ddim for --policy.objective=diffusion, euler for --policy.objective=flow).",
        )
        _require(
            self.num_inference_steps >= 1,
            f"num_inference_steps must be >= 1, got {self.num_inference_steps}.",
        )
        if self.objective == "diffusion":
            _require(
                self.num_inference_steps <= self.num_train_timesteps,
                f"num_inference_steps={self.num_inference_steps} exceeds num_train_timesteps={self.num_train_timesteps}.",
            )
        _require(
            self.dim_model % self.n_heads == 0,
            f"dim_model={self.dim_model} must be divisible by n_heads={self.n_heads}.",
        )
        _require(
            self.sketch_loss_weight >= 0 and self.action_loss_weight > 0,
            "Loss weights must be >= 0 (action > 0).",
        )
        _require(
            0.0 <= self.attention_dropout < 1.0,
            f"attention_dropout must be in [0, 1), got {self.attention_dropout}.",
        )
        _require(
            self.vision_backbone.startswith("resnet"),
            f"vision_backbone must be a ResNet, got {self.vision_backbone}.",
        )
        _require(
            self.vision_backbone_width >= 16 and self.vision_backbone_width % 16 == 0,
            f"vision_backbone_width must be a multiple of 16 (GroupNorm's groups of 16 channels), "
            f"got {self.vision_backbone_width}.",
        )
        _require(
            1 <= self.vision_backbone_stages <= 4,
            f"vision_backbone_stages must be 1-4 (ResNet's residual stages), got {self.vision_backbone_stages}.",
        )
        _require(
            self.pretrained_backbone_weights is None or (self.vision_backbone_width == 64),
            "pretrained_backbone_weights need torchvision's width: set --policy.vision_backbone_width=64.",
        )
        _require(
            not (self.use_group_norm and self.pretrained_backbone_weights),
            "use_group_norm replaces BatchNorm and would ruin pretrained weights; set one of them off.",
        )

    # ------------------------------------------------------------------ LeRobot plumbing

    def get_optimizer_preset(self) -> AdamWConfig:
        return AdamWConfig(
            lr=self.optimizer_lr,
            betas=self.optimizer_betas,
            eps=self.optimizer_eps,
            weight_decay=self.optimizer_weight_decay,
            grad_clip_norm=self.optimizer_grad_clip_norm,
        )

    def get_scheduler_preset(self) -> DiffuserSchedulerConfig:
        return DiffuserSchedulerConfig(name=self.scheduler_name, num_warmup_steps=self.scheduler_warmup_steps)

    def validate_features(self) -> None:
        if not self.image_features and self.env_state_feature is None and self.robot_state_feature is None:
            raise ValueError("PAM needs at least one observation: images, environment state or robot state.")
        if self.use_sketch and self.sketch_state_key not in self.input_features:
            raise ValueError(
                f"The sketch describes {self.sketch_state_key!r}, which is not an input feature "
                f"({list(self.input_features)}). Set --policy.sketch_state_key or --policy.use_sketch=false."
            )
        if self.image_features:
            shapes = {tuple(ft.shape) for ft in self.image_features.values()}
            _require(
                len(shapes) == 1,
                f"All cameras must share one shape (after --policy.resize_shape); got {shapes}.",
            )
            (channels, height, width) = next(iter(shapes))
            size = self.resize_shape or (height, width)
            if self.crop_shape is not None:
                _require(
                    self.crop_shape[0] <= size[0] and self.crop_shape[1] <= size[1],
                    f"crop_shape {self.crop_shape} does not fit images of size {size}; lower --policy.crop_shape.",
                )

    def set_dataset_feature_metadata(self, features: dict) -> None:
        """Called by LeRobot's make_policy: remember the state's names (saved with the config)."""
        names = (features.get(self.sketch_state_key) or {}).get("names")
        if isinstance(names, dict):  # some datasets nest names per axis
            names = next(iter(names.values()), None)
        if isinstance(names, (list, tuple)):
            self.sketch_state_names = [str(name) for name in names]

    @property
    def sketch_dims(self) -> list[int]:
        """State dimensions described by the sketch (excluded ones removed). Paper: App. A.1 (grippers excluded)."""
        from lerobot_pam.joint_paths import resolve_excluded_dims

        state = self.input_features.get(self.sketch_state_key)
        if state is None:
            raise ValueError(
                f"{self.sketch_state_key!r} is not an input feature; set --policy.sketch_state_key."
            )
        dim = state.shape[-1]
        excluded = resolve_excluded_dims(self.sketch_state_names, self.sketch_exclude_dims, dim)
        return [i for i in range(dim) if i not in excluded]

    @property
    def sketch_dim(self) -> int:
        return len(self.sketch_dims)

    @property
    def observation_delta_indices(self) -> list[int]:
        return list(range(1 - self.n_obs_steps, 1))

    @property
    def action_delta_indices(self) -> list[int]:
        return list(range(1 - self.n_obs_steps, 1 - self.n_obs_steps + self.horizon))

    @property
    def reward_delta_indices(self) -> None:
        return None

    @property
    def sketch_lead_offset(self) -> int:
        """Discrete lead k_lead = floor(eta * K + 0.5), half-integers rounded up (Appendix B.2)."""
        from lerobot_pam.sampler import lead_offset

        return lead_offset(self.sketch_lead, self.num_inference_steps)


def _require(condition: bool, message: str) -> None:
    if not condition:
        message = f"PamConfig: {message}"
        if draccus_decoding():  # draccus replaces it by "Couldn't instantiate class PamConfig": say it first
            logging.getLogger(__name__).error(message)
        raise ValueError(message)
