"""`PamPolicy`: orchestrates encoder, joint denoiser, objective and staggered sampler.

forward                 -> training loss (Eq. 5, Diffusion Forcing: one level per stream per example)
predict_action_chunk    -> sample (Algorithm 1), optionally with the decoded sketch path
select_action / reset   -> observation and action queues, like LeRobot's diffusion policy
update                  -> step count and EMA of the weights (LeRobot's trainer calls it after each step)
guards                  -> policy_guards (NaN/inf losses, actions and weights, corrupt files, missing
                           observation features), compatibility (robot features, control rate), finite
                           (non-finite gradients): errors that name the cause and the fix, never silent
"""

from __future__ import annotations

import logging
from collections import deque
from pathlib import Path

import torch
import torch.nn.functional as F  # noqa: N812
from huggingface_hub.constants import SAFETENSORS_SINGLE_FILE
from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot.policies.utils import populate_queues
from lerobot.utils.constants import ACTION, OBS_ENV_STATE, OBS_IMAGES, OBS_STATE
from safetensors import safe_open
from torch import Tensor, nn

from lerobot_pam.compatibility import require_matching_features, require_matching_rate
from lerobot_pam.configuration_pam import PamConfig
from lerobot_pam.denoiser import JointDenoiser
from lerobot_pam.ema import ema_decay, make_average, update_average
from lerobot_pam.finite import guard_optimizer_steps
from lerobot_pam.objectives import make_objective
from lerobot_pam.observation import ObservationEncoder
from lerobot_pam.policy_guards import (
    UNREADABLE,
    require_finite_actions,
    require_finite_loss,
    require_finite_weights,
    require_intact_file,
    require_observation_features,
    unreadable_file,
    write_weights_checksum,
)
from lerobot_pam.precision import check_training_precision, warn_if_slow_bf16
from lerobot_pam.processor_pam import CONFIGURATION, SKETCH_MAX, SKETCH_MIN, SKETCH_TARGET
from lerobot_pam.ranks import require_same_on_every_rank
from lerobot_pam.rtc import make_action_guide, push_new_observation
from lerobot_pam.run_context import training_config
from lerobot_pam.sampler import continuous_schedule, discrete_schedule, staggered_sample
from lerobot_pam.seams import RUNTIME_DATASET_META
from lerobot_pam.sketch import SketchNormalizer, basis_matrix, phase_grid
from lerobot_pam.vision import grids_of_checkpoint

SKETCH_DECODE_PHASES = 64  # points of the decoded sketch path handed to callers


class PamModel(nn.Module):
    """Observation encoder + joint denoiser: the weights that are trained and averaged."""

    def __init__(self, config: PamConfig):
        super().__init__()
        self.encoder = ObservationEncoder(config)
        sketch_dim = config.sketch_dim if config.use_sketch else None
        self.denoiser = JointDenoiser(
            action_dim=config.action_feature.shape[0],
            horizon=config.horizon,
            obs_feature_dim=self.encoder.feature_dim,
            num_obs=config.n_obs_steps,
            sketch_dim=sketch_dim,
            num_sketch_tokens=config.num_control_points - 1,
            dim=config.dim_model,
            n_layers=config.n_layers,
            n_heads=config.n_heads,
            ff_multiplier=config.dim_feedforward_multiplier,
            dropout=config.attention_dropout,
            attention=config.attention,
        )

    def encode(self, batch: dict[str, Tensor]) -> Tensor:
        """Observation steps -> cross-attention memory (B, n_obs, D), computed once per chunk."""
        return self.denoiser.encode_memory(self.encoder(batch))


class PamPolicy(PreTrainedPolicy):
    config_class = PamConfig
    name = "pam"

    def __init__(self, config: PamConfig, dataset_meta=None, **kwargs):
        super().__init__(config)
        config.validate_features()
        meta = dataset_meta if dataset_meta is not None else RUNTIME_DATASET_META.of(config, None)
        if meta is not None and getattr(meta, "fps", None):
            config.training_fps = float(meta.fps)  # the checkpoint knows its control rate
        warn_if_slow_bf16(config.use_amp, config.device)
        self.config = config
        self.model = PamModel(config)
        self.average = make_average(self.model) if config.use_ema else None
        guard_optimizer_steps(self)  # a non-finite gradient stops training like a non-finite loss
        self.register_buffer("ema_step", torch.zeros((), dtype=torch.long))
        self.objective = make_objective(config)
        self.schedule = self._build_schedule()
        basis = basis_matrix(config.num_control_points, phase_grid(SKETCH_DECODE_PHASES))
        self.register_buffer("decode_basis", torch.tensor(basis, dtype=torch.float32), persistent=False)
        self._compiled_denoiser = None  # compile_training: built on the first training step
        self._first_step_checked = False  # metric keys across ranks (ranks.py), precision (precision.py)
        self.last_sketch_path: Tensor | None = None  # (B, P, d_q) of the latest replan, for inspection
        self.reset()

    # ------------------------------------------------------------------ LeRobot interface

    def get_optim_params(self) -> list[dict]:
        """Table 7: weight decay 0.1 on denoiser matrices, 1e-6 on the observation encoder;
        biases, norms and embeddings are not decayed (as in Diffusion Policy's transformer)."""
        encoder = list(self.model.encoder.parameters())
        decay, no_decay = [], []
        for name, param in self.model.denoiser.named_parameters():
            is_matrix = param.ndim >= 2 and "position" not in name
            (decay if is_matrix else no_decay).append(param)
        groups = [
            {"params": decay, "weight_decay": self.config.optimizer_weight_decay},
            {"params": no_decay, "weight_decay": 0.0},
            {"params": encoder, "weight_decay": self.config.optimizer_encoder_weight_decay},
        ]
        return [group for group in groups if group["params"]]

    def reset(self) -> None:
        """Clear the observation and action queues; call on env.reset()."""
        self._queues = {
            OBS_STATE: deque(maxlen=self.config.n_obs_steps),
            ACTION: deque(maxlen=self.config.n_action_steps),
        }
        if self.config.image_features:
            self._queues[OBS_IMAGES] = deque(maxlen=self.config.n_obs_steps)
        if self.config.env_state_feature:
            self._queues[OBS_ENV_STATE] = deque(maxlen=self.config.n_obs_steps)

    def update(self) -> None:
        """Called by lerobot-train after every optimizer step: count it (`ema_step`, saved with the
        weights, counts optimizer steps with or without EMA) and take the EMA step.

        Paper: Table 7 (EMA weights are evaluated)."""
        self.ema_step += 1
        if self.average is None:
            return
        decay = ema_decay(int(self.ema_step), self.config.ema_power, self.config.ema_max_decay)
        update_average(self.average, self.model, decay)

    @property
    def inference_model(self) -> PamModel:
        """The EMA weights when EMA is on (evaluation and checkpoints use them)."""
        return self.average if self.average is not None else self.model

    def restart_average(self) -> None:
        """Fine-tuning starts here: train on from the checkpoint's inference (EMA) weights, the weights
        that were evaluated and shipped, and average anew from them with the warm-up of a fresh run
        (`ema_step` 0), so the new data moves the weights that are evaluated and saved from the first
        steps. A full checkpoint and its EMA-only export therefore fine-tune alike."""
        start = {name: value.clone() for name, value in self.inference_model.state_dict().items()}
        self.model.load_state_dict(start)
        if self.average is not None:
            self.average.load_state_dict(start)
        self.ema_step.zero_()

    # ------------------------------------------------------------------ training

    def forward(self, batch: dict[str, Tensor], reduction: str = "mean") -> tuple[Tensor, dict]:
        """Eq. 5: lambda_Z * MSE_sketch + lambda_A * MSE_action, one level per stream per example.

        Paper: Eq. 5; Sec. 3.3 (one level per stream per example); App. B.2 (each stream's MSE averaged
        before weighting)."""
        batch = self._with_stacked_images(batch, add_time_dim=True)
        memory = self.model.encode(batch)  # (B, S, D)
        clean_action = batch[ACTION]  # (B, H, d_a)
        num = clean_action.shape[0]
        action_level = self.objective.sample_levels(num, clean_action.device)
        action_noise = torch.randn_like(clean_action)
        noisy_action = self.objective.corrupt(clean_action, action_noise, action_level)
        noisy_sketch = sketch_network_level = None
        if self.config.use_sketch:
            clean_sketch = self._sketch_target(batch)  # (B, M-1, d_q)
            sketch_level = (
                action_level
                if self.config.shared_time_training
                else (self.objective.sample_levels(num, clean_action.device))
            )
            sketch_noise = torch.randn_like(clean_sketch)
            noisy_sketch = self.objective.corrupt(clean_sketch, sketch_noise, sketch_level)
            sketch_network_level = self.objective.network_level(sketch_level)
        u_sketch, u_action = self._training_denoiser()(
            noisy_sketch,
            noisy_action,
            sketch_network_level,
            self.objective.network_level(action_level),
            memory,
        )
        action_error = F.mse_loss(
            u_action, self.objective.target(clean_action, action_noise), reduction="none"
        )
        action_per_example, action_loss = self._action_loss(action_error, batch)  # (B,), ()
        per_example = self.config.action_loss_weight * action_per_example  # (B,)
        loss = self.config.action_loss_weight * action_loss
        info = {"action_loss": action_loss.item()}
        if self.config.use_sketch:
            sketch_error = F.mse_loss(
                u_sketch, self.objective.target(clean_sketch, sketch_noise), reduction="none"
            )
            per_example = per_example + self.config.sketch_loss_weight * sketch_error.mean(dim=(1, 2))
            loss = loss + self.config.sketch_loss_weight * sketch_error.mean()
            info["sketch_loss"] = sketch_error.mean().item()
        require_finite_loss(info, int(self.ema_step) + 1, self.config)  # + 1: this step (survives resume)
        if self.training and not self._first_step_checked:
            self._check_first_training_step(info, clean_action.device.type)
        if reduction == "none":
            return per_example, info
        return loss, info

    def _check_first_training_step(self, info: dict, device_type: str) -> None:
        """Once per process: every rank logs the same metric keys (LeRobot all-reduces them by position
        across ranks) and the step runs in the precision the config asks for (precision.py)."""
        require_same_on_every_rank("PAM's training metric keys", sorted(info))
        check_training_precision(self.config.dtype, device_type)
        self._first_step_checked = True

    def _action_loss(self, action_error: Tensor, batch: dict[str, Tensor]) -> tuple[Tensor, Tensor]:
        """Per-example (B,) and batch () mean of the action error (B, H, d_a).

        With do_mask_loss_for_padding, steps past the episode end (`action_is_pad`) count for
        nothing and the means divide by the valid steps (x d_a), as LeRobot's diffusion policy does.
        """
        if not self.config.do_mask_loss_for_padding:
            return action_error.mean(dim=(1, 2)), action_error.mean()
        if "action_is_pad" not in batch:
            raise ValueError(
                "--policy.do_mask_loss_for_padding=true needs 'action_is_pad' in the batch (LeRobot's datasets add "
                "it for delta windows); train through lerobot-train or set --policy.do_mask_loss_for_padding=false."
            )
        valid = (~batch["action_is_pad"])[..., None].to(action_error.dtype)  # (B, H, 1)
        masked = action_error * valid  # (B, H, d_a)
        dim = action_error.shape[-1]
        per_example = masked.sum(dim=(1, 2)) / (valid.sum(dim=(1, 2)) * dim).clamp_min(1)  # (B,)
        return per_example, masked.sum() / (valid.sum() * dim).clamp_min(1)

    def _training_denoiser(self):
        """The denoiser's forward for training steps: torch.compiled once with compile_training.

        Kept as a plain attribute (a compiled function, not a submodule), so the state dict, the
        EMA copy and inference are untouched.
        """
        if not self.config.compile_training:
            return self.model.denoiser
        if self._compiled_denoiser is None:
            self._compiled_denoiser = torch.compile(self.model.denoiser.forward)
        return self._compiled_denoiser

    def _sketch_target(self, batch: dict[str, Tensor]) -> Tensor:
        if SKETCH_TARGET not in batch:
            raise KeyError(
                f"The training batch has no {SKETCH_TARGET!r}. PAM's preprocessor computes it from the "
                "dataset `index`: build processors with make_pam_pre_post_processors (lerobot-train does), "
                "or set --policy.use_sketch=false for the action-only backbone."
            )
        return batch[SKETCH_TARGET].to(batch[ACTION].dtype)

    # ------------------------------------------------------------------ inference

    def _build_schedule(self):
        lead = self.config.sketch_lead if self.config.use_sketch else 0.0
        if self.objective.discrete:
            return discrete_schedule(self.objective.inference_levels(self.config.num_inference_steps), lead)
        return continuous_schedule(self.config.num_inference_steps, lead)

    def supports_rtc(self) -> bool:
        """Real-time chunking (lerobot-rollout --inference.type=rtc), both objectives: see rtc.py."""
        return True

    @property
    def num_function_evaluations(self) -> int:
        """NFE per action chunk: K + k_lead (discrete) or K + ceil(eta K) (Euler). Paper: Sec. 3.3, App. B.2."""
        return len(self.schedule)

    @torch.no_grad()
    def predict_action_chunk(
        self,
        batch: dict[str, Tensor],
        noise: Tensor | None = None,
        return_sketch: bool = False,
        sketch_noise: Tensor | None = None,
        generator: torch.Generator | None = None,
        inference_delay: int | None = None,
        prev_chunk_left_over: Tensor | None = None,
        execution_horizon: int | None = None,
        sketch_hook=None,
    ) -> Tensor | tuple[Tensor, Tensor]:
        """Sample the executable chunk (B, n_action_steps, d_a), normalized.

        With `return_sketch=True` also returns the decoded absolute sketch path (B, P, d_q) in the
        configuration's own units, its first point the current configuration (never executed).
        `noise` / `sketch_noise` fix the initial action (B, H, d_a) / sketch (B, M-1, d_q) noise.
        `sketch_hook(k, call, sketch) -> sketch` sees (and may replace) the sketch state the network
        reads at call k: the recording/replay of the sketch intervention (intervention.py).

        Real-time chunking (LeRobot's RTC engine passes `inference_delay` / `prev_chunk_left_over`,
        optionally `execution_horizon`): the observation joins the history queues, the action
        stream is guided toward the previous chunk's leftover, and the chunk runs from the current
        step to the end of the horizon (B, horizon - n_obs_steps + 1, d_a). See rtc.py.

        Paper: Eq. 1 and Alg. 1 (A is executed; Z is returned for inspection only).
        """
        require_observation_features(self.config, batch)
        rtc_call = inference_delay is not None or prev_chunk_left_over is not None
        guide = None
        if rtc_call:
            self._queues = push_new_observation(self._queues, self._with_stacked_images(batch))
            guide = make_action_guide(self, prev_chunk_left_over, inference_delay, execution_horizon)
        queues_populated = any(len(q) > 0 for key, q in self._queues.items() if key != ACTION)
        if queues_populated:
            observation = {k: torch.stack(list(self._queues[k]), dim=1) for k in self._queues if k != ACTION}
        else:
            observation = self._with_stacked_images(dict(batch), add_time_dim=True)
        normalized_sketch, actions = self._sample(
            observation, noise, sketch_noise, generator, guide, sketch_hook
        )
        start = self.config.n_obs_steps - 1
        actions = actions[:, start:] if rtc_call else actions[:, start : start + self.config.n_action_steps]
        if not return_sketch:
            return actions
        if normalized_sketch is None:
            raise ValueError("This policy has no sketch (use_sketch=false): call with return_sketch=False.")
        return actions, self.decode_sketch(normalized_sketch, batch)

    def _sample(
        self, observation, noise, sketch_noise, generator, guide=None, sketch_hook=None
    ) -> tuple[Tensor | None, Tensor]:
        """Alg. 1 from independent Gaussian noise; actions checked finite, then both outputs clipped to
        [-1, 1]. Paper: Alg. 1, App. B.2."""
        model = self.inference_model
        encoded = model.encode(observation)  # (B, S, D), once per chunk
        num, device = encoded.shape[0], encoded.device
        memory = model.denoiser.prepare_memory(
            encoded
        )  # each block's cross-attention keys/values, for every call
        action_shape = (num, self.config.horizon, self.config.action_feature.shape[0])
        action = noise if noise is not None else torch.randn(action_shape, device=device, generator=generator)
        sketch = None
        if self.config.use_sketch:
            sketch_shape = (num, self.config.num_control_points - 1, self.config.sketch_dim)
            sketch = (
                sketch_noise
                if sketch_noise is not None
                else (torch.randn(sketch_shape, device=device, generator=generator))
            )

        def network_level(level) -> Tensor:  # a timestep or gamma -> what the denoiser embeds (B,)
            return self.objective.network_level(torch.full((num,), level, device=device))

        sketch_only = self.config.use_sketch and not model.denoiser.sketch_reads_actions

        def denoise(z, a, call):
            z_level = network_level(call.sketch_level) if z is not None else None
            if sketch_only and call.action_next is None:  # actions held: only the sketch output is used
                return model.denoiser.forward_sketch(z, z_level, memory), None
            u_sketch, u_action = model.denoiser(z, a, z_level, network_level(call.action_level), memory)
            if guide is not None:  # real-time chunking guides the action stream only
                u_action = guide(a, u_action, call.action_level)
            return u_sketch, u_action

        def update(x, u, level, next_level):
            return self.objective.update(x, u, level, next_level, generator=generator)

        sketch, action = staggered_sample(denoise, update, sketch, action, self.schedule, sketch_hook)
        require_finite_actions(action, observation)  # before the clamp, which would hide +-inf
        limit = self.config.clip_sample_range
        return (sketch.clamp(-limit, limit) if sketch is not None else None), action.clamp(-limit, limit)

    def decode_sketch(self, normalized_sketch: Tensor, batch: dict[str, Tensor]) -> Tensor:
        """Normalized coefficients (B, M-1, d_q) -> absolute path q_t + sum_m B_m(phi) z_m (B, P, d_q).

        Paper: Eq. 4 with z_0 = 0 restored and the sketch normalizer inverted (App. B.2)."""
        missing = [key for key in (SKETCH_MIN, SKETCH_MAX, CONFIGURATION) if key not in batch]
        if missing:
            raise KeyError(
                f"Decoding the sketch needs {missing} from PAM's preprocessor (its sketch step adds the "
                "current configuration and the sketch statistics); pass the batch through the preprocessor."
            )
        normalizer = SketchNormalizer(batch[SKETCH_MIN], batch[SKETCH_MAX])
        coeffs = normalizer.unnormalize(normalized_sketch.float())  # (B, M-1, d_q)
        coeffs = torch.cat([torch.zeros_like(coeffs[:, :1]), coeffs], dim=1)  # restore z_0 = 0
        relative = torch.einsum("pm,bmd->bpd", self.decode_basis.to(coeffs.device), coeffs)
        return batch[CONFIGURATION].float()[:, None] + relative

    @torch.no_grad()
    def select_action(self, batch: dict[str, Tensor], noise: Tensor | None = None) -> Tensor:
        """One action per call; replans every n_action_steps from the last n_obs_steps observations.

        Paper: App. B.2 (2 observation steps, 16 predicted, 8 executed)."""
        batch = dict(batch)
        batch.pop(ACTION, None)
        require_observation_features(self.config, batch)
        batch = self._with_stacked_images(batch)
        self._queues = populate_queues(self._queues, batch)
        if len(self._queues[ACTION]) == 0:
            can_decode = self.config.use_sketch and all(
                k in batch for k in (SKETCH_MIN, SKETCH_MAX, CONFIGURATION)
            )
            if can_decode:
                actions, self.last_sketch_path = self.predict_action_chunk(
                    batch, noise=noise, return_sketch=True
                )
            else:
                actions = self.predict_action_chunk(batch, noise=noise)
            self._queues[ACTION].extend(actions.transpose(0, 1))
        return self._queues[ACTION].popleft()

    def set_observation_history(self, observations: list[dict[str, Tensor]]) -> None:
        """Make the observation queues what `select_action` holds after seeing `observations` (preprocessed
        batches, oldest first, the newest the current one) at the control rate: fewer than n_obs_steps
        repeat the oldest, as at an episode's start. For callers that see frames at another rate than
        they predict (the policy server); an RTC call on the newest adds nothing."""
        self.reset()
        for batch in observations:
            batch = self._with_stacked_images({k: v for k, v in batch.items() if k != ACTION})
            self._queues = populate_queues(self._queues, batch, exclude_keys=[ACTION])

    def _with_stacked_images(self, batch: dict[str, Tensor], add_time_dim: bool = False) -> dict[str, Tensor]:
        """Stack cameras into OBS_IMAGES (B, [S,] n_cams, C, H, W); optionally add a time axis."""
        batch = dict(batch)
        if add_time_dim:
            for key in [OBS_STATE, OBS_ENV_STATE, *self.config.image_features]:
                if key in batch and batch[key].ndim == (4 if key in self.config.image_features else 2):
                    batch[key] = batch[key].unsqueeze(1)
        if self.config.image_features:
            batch[OBS_IMAGES] = torch.stack([batch[key] for key in self.config.image_features], dim=-4)
        return batch

    # ------------------------------------------------------------------ checkpoint files (policy_guards)

    def _save_pretrained(self, save_directory: Path, state_dict: dict[str, Tensor] | None = None) -> None:
        """LeRobot's saving, plus a checksum of the weights in the file's metadata (checked at load). The
        config is saved without --policy.sketch_dataset_root, a folder of this machine and this run: a
        fine-tune or an evaluation of the checkpoint reads the dataset it is given (a resume reads the
        run's own train_config.json, which keeps it)."""
        sketch_root, self.config.sketch_dataset_root = self.config.sketch_dataset_root, None
        try:
            super()._save_pretrained(save_directory, state_dict)
        finally:
            self.config.sketch_dataset_root = sketch_root
        write_weights_checksum(Path(save_directory) / SAFETENSORS_SINGLE_FILE)

    @classmethod
    def from_pretrained(cls, pretrained_name_or_path, *args, **kwargs) -> PamPolicy:
        """LeRobot's loading, plus: running the checkpoint at another control rate than its data's is an error,
        and a training run that loads it without --resume (fine-tuning) restarts its EMA (restart_average);
        --resume continues the saved average and step count."""
        policy = super().from_pretrained(pretrained_name_or_path, *args, **kwargs)
        require_matching_rate(policy.config)
        run = training_config()
        if run is not None and not run.resume:
            steps, weights = int(policy.ema_step), "EMA weights" if policy.average is not None else "weights"
            policy.restart_average()
            logging.info(
                f"PAM fine-tunes {pretrained_name_or_path} from its {weights} ({steps} steps of its own "
                "training); the average restarts from them (ema_step 0)."
            )
        return policy

    @classmethod
    def _load_as_safetensor(
        cls, model: PamPolicy, model_file: str, map_location: str, strict: bool
    ) -> PamPolicy:
        """LeRobot's loading, plus: an unreadable, altered or non-finite file, or a checkpoint of another
        robot's features, is an error naming it. A checkpoint trained at another image size loads, each
        spatial softmax keeping this config's grid (``vision.grids_of_checkpoint``). An EMA-only export
        loaded with use_ema=true starts its average from the export's weights, and LeRobot is not shown
        the average's keys as missing (a warning naming every weight of the model twice over, for what is
        the expected case)."""
        require_matching_features(Path(model_file).parent, model.config)
        try:
            require_intact_file(model_file)
            with safe_open(model_file, "pt") as weights:
                has_average = any(key.startswith("average.") for key in weights.keys())  # noqa: SIM118
                grid_shapes = {
                    key: tuple(weights.get_slice(key).get_shape())
                    for key in weights.keys()  # noqa: SIM118
                    if key.endswith(".pos_grid")
                }
            average = model.average if not has_average else None
            if average is not None:
                model.average = None  # LeRobot then expects the weights the export holds, no more
            try:
                with grids_of_checkpoint(model, grid_shapes) as regridded:
                    model = super()._load_as_safetensor(model, model_file, map_location, strict)
            finally:
                if average is not None:
                    model.average = average
            if regridded:
                logging.info(
                    "%s was trained at another image size (crop_shape/resize_shape): its weights load, and "
                    "the spatial softmax of %s takes this config's feature-map grid",
                    model_file,
                    ", ".join(regridded),
                )
        except UNREADABLE as error:
            raise unreadable_file(model_file, error) from error
        if average is not None:
            average.load_state_dict(model.model.state_dict())  # not the fresh model's random weights
        require_finite_weights(model, model_file)
        return model
