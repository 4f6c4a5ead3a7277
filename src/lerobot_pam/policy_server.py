"""``lerobot-pam-policy-server``: LeRobot's async-inference ``PolicyServer``, serving PAM checkpoints.

LeRobot's async inference runs the policy on one machine (``policy_server``, gRPC) and the robot on
another (``robot_client``). Its 0.6.1 server refuses every policy type outside a hard-coded
allow-list (``SUPPORTED_POLICIES``) and never registers third-party plugins. This runs
``lerobot.async_inference.policy_server.serve`` itself, with two module-level names bound
differently for the duration of :func:`main`:

* ``policy_server.SUPPORTED_POLICIES`` -> LeRobot's list plus ``"pam"``;
* ``policy_server.PolicyServer`` -> :class:`PamPolicyServer`, LeRobot's servicer with four members
  wrapped (each calls LeRobot's own, or leaves a non-PAM policy to it, and adds to it: see the class).

Why this is the cleanest mechanism LeRobot 0.6.1 allows: the allow-list is a module global that
``SendPolicyInstructions`` reads at call time, with no parameter or registry to extend it, and
``serve()`` builds its servicer by the module-level name ``PolicyServer``, with no way to pass one
in. Swapping those two names (restored on exit) rather than copying
``serve()`` or ``SendPolicyInstructions`` keeps the gRPC service, its thread pool, the observation
filtering, the action timing and every flag exactly LeRobot's, and LeRobot's unmodified
``robot_client`` drives it with ``--policy_type=pam``. ``serve`` is ``draccus.wrap``-ed on
``PolicyServerConfig``; the flags are parsed here into :class:`PamPolicyServerConfig` (LeRobot's
flags plus ``--rename_map`` and ``--sketch_log``) and handed to the undecorated function
(``serve.__wrapped__``, kept by ``functools.wraps``). Plugins are registered before parsing, and
the LeRobot version is checked first (the wrapped methods are those of the supported versions). Each
name this reads, swaps or wraps is a seam of :mod:`lerobot_pam.seams` (``SERVER_SEAMS``), all
checked before serving: a later LeRobot without one is an error naming it, not a silently unwrapped
method.

The sketch does not travel back to the robot: the reply is a pickled ``list[TimedAction]`` that the
0.6.1 client reads for timestep, timestamp and action only (and rebuilds where chunks overlap). An
extra attribute would unpickle there and go unread; a new field or message would change the
protocol. So the server logs where each chunk's sketch ends and, with ``--sketch_log``, appends the
whole decoded path (in the robot's joint units, with its joint names) to a JSON-lines file.

    lerobot-pam-policy-server --host=0.0.0.0 --port=8080 --fps=10 \\
        --rename_map='{"observation.images.top": "observation.image"}' --sketch_log=outputs/sketches.jsonl
"""

from __future__ import annotations

import json
import logging
import pickle  # nosec: LeRobot's wire format; this server reads exactly what LeRobot's does
import signal
import time
from dataclasses import dataclass, field
from pathlib import Path

import draccus
import grpc
import torch
from lerobot.async_inference.configs import PolicyServerConfig
from lerobot.async_inference.helpers import RemotePolicyConfig
from lerobot.transport import services_pb2  # type: ignore
from lerobot.utils.constants import OBS_STATE
from lerobot.utils.import_utils import register_third_party_plugins

from lerobot_pam.modeling_pam import PamPolicy
from lerobot_pam.remote_checks import require_free_port, require_robot_features
from lerobot_pam.seams import (
    POLICY_SERVER,
    SERVE,
    SERVER_ACTIONS_PER_CHUNK,
    SERVER_SEAMS,
    SUPPORTED_POLICIES,
    require_supported_lerobot,
)


@dataclass
class PamPolicyServerConfig(PolicyServerConfig):
    """LeRobot's policy-server flags, plus the two a PAM deployment needs that 0.6.1 cannot send."""

    rename_map: dict[str, str] = field(
        default_factory=dict,
        metadata={
            "help": "robot feature name -> checkpoint feature name, used when the client sends none "
            "(LeRobot 0.6.1's robot_client never does)"
        },
    )
    sketch_log: str | None = field(
        default=None, metadata={"help": "append each chunk's decoded sketch to this JSON-lines file"}
    )


LeRobotPolicyServer = POLICY_SERVER.resolve()  # lerobot.async_inference.policy_server.PolicyServer


class PamPolicyServer(LeRobotPolicyServer):
    """LeRobot's ``PolicyServer``. For any policy it applies the server's ``--rename_map`` when the
    client sends none, to the preprocessor (as LeRobot does) and to the cameras' lookup before it
    (``policy_image_features``), and sends every refusal back as a gRPC INVALID_ARGUMENT naming it.
    For a PAM checkpoint it also

    * refuses one whose input features the robot does not provide, at the handshake (the client
      logs it and exits), instead of failing on every observation after it;
    * samples as lerobot-rollout's RTC does: each chunk's observation joins PAM's observation history
      and the client gets up to the whole predicted horizon (``--actions_per_chunk`` <= 15 at the
      defaults);
    * logs each chunk's latency and where its sketch ends, and appends the sketch to ``--sketch_log``.
    """

    def __init__(self, config: PamPolicyServerConfig):
        super().__init__(config)
        SERVER_ACTIONS_PER_CHUNK.of(self)  # read by _get_action_chunk: a later LeRobot's rename fails here
        self.rename_map: dict[str, str] = {}
        self._sketch: torch.Tensor | None = None  # (P, d_q) decoded path of the chunk being predicted
        self._sketch_names: list[str] | None = None

    @property
    def policy_image_features(self):
        """The policy's cameras keyed by the robot's names: LeRobot resizes them before renaming."""
        to_robot = {new: old for old, new in self.rename_map.items()}
        return {to_robot.get(key, key): feature for key, feature in self.policy.config.image_features.items()}

    def SendPolicyInstructions(self, request, context):  # noqa: N802  (gRPC method name)
        """LeRobot's policy loading, with the rename map filled in and the robot's features checked."""
        try:
            specs = pickle.loads(request.data)  # nosec
            if isinstance(specs, RemotePolicyConfig):
                specs.rename_map = specs.rename_map or dict(self.config.rename_map)
                self.rename_map = dict(specs.rename_map)
                request = services_pb2.PolicySetup(data=pickle.dumps(specs))
            response = super().SendPolicyInstructions(request, context)
            if isinstance(self.policy, PamPolicy):
                self._prepare_pam(specs)
            return response
        except Exception as error:  # noqa: BLE001  (every refusal goes back to the client, named)
            self.policy = None
            self.logger.error(f"Refused the policy instructions: {error}")
            context.abort(grpc.StatusCode.INVALID_ARGUMENT, f"lerobot-pam-policy-server: {error}")

    def _prepare_pam(self, specs: RemotePolicyConfig) -> None:
        """Check the robot against the checkpoint; keep the sketch's joint names; say the chunk and rate."""
        config = self.policy.config
        require_robot_features(config, specs.lerobot_features, self.rename_map, specs.pretrained_name_or_path)
        most = config.horizon - config.n_obs_steps + 1
        if specs.actions_per_chunk > most:
            self.logger.warning(
                f"This PAM checkpoint predicts {most} actions from the current step (horizon - n_obs_steps "
                f"+ 1): the client's --actions_per_chunk={specs.actions_per_chunk} gets {most}."
            )
        names = (specs.lerobot_features.get(OBS_STATE) or {}).get("names")
        use_names = config.use_sketch and config.sketch_state_key == OBS_STATE and names
        self._sketch_names = [names[i] for i in config.sketch_dims] if use_names else None
        fps = config.training_fps
        if not fps:
            return
        rate = f"This PAM checkpoint was trained at {fps:g} fps: run the robot client with --fps={fps:g}"
        if abs(fps - self.config.fps) > 1e-6:
            self.logger.warning(f"{rate}, and this server with --fps={fps:g} (now {self.config.fps}).")
        else:
            self.logger.info(f"{rate}.")

    def _get_action_chunk(self, observation: dict[str, torch.Tensor]) -> torch.Tensor:
        """PAM's chunk (up to the client's actions_per_chunk) and its decoded sketch.

        Called as lerobot-rollout's RTC engine calls PAM, with no previous chunk to guide onto: the
        observation joins PAM's n_obs_steps history (the server never calls ``select_action``) and
        every predicted step from the current one comes back (horizon - n_obs_steps + 1, 15 at the
        defaults), sampled exactly as ``select_action`` samples its first n_action_steps.
        """
        if not isinstance(self.policy, PamPolicy):
            return super()._get_action_chunk(observation)
        self._sketch, predict = None, self.policy.predict_action_chunk
        if self.policy.config.use_sketch:
            chunk, sketch = predict(observation, return_sketch=True, inference_delay=0)
            self._sketch = sketch[0].detach().cpu()
        else:
            chunk = predict(observation, inference_delay=0)
        return chunk[:, : self.actions_per_chunk, :]

    def _predict_action_chunk(self, observation_t):
        """LeRobot's chunk prediction, timed; for PAM the chunk is logged and its sketch saved."""
        start = time.perf_counter()
        chunk = super()._predict_action_chunk(observation_t)
        if isinstance(self.policy, PamPolicy):
            self._report_chunk(observation_t, len(chunk), (time.perf_counter() - start) * 1e3)
        return chunk

    def _report_chunk(self, observation_t, num_actions: int, latency_ms: float) -> None:
        """One log line per chunk; with --sketch_log, one JSON line with the decoded sketch."""
        step = observation_t.get_timestep()
        message = f"PAM chunk for observation #{step}: {num_actions} actions in {latency_ms:.1f} ms"
        if self._sketch is not None:
            names = self._sketch_names or [f"q{i}" for i in range(self._sketch.shape[-1])]
            end = ", ".join(f"{name}={value:.3g}" for name, value in zip(names, self._sketch[-1].tolist()))
            message += f"; sketch ends at {end}"
        self.logger.info(message)
        if self._sketch is None or not self.config.sketch_log:
            return
        record = {
            "timestep": step,
            "timestamp": observation_t.get_timestamp(),
            "latency_ms": round(latency_ms, 2),
            "names": self._sketch_names,
            "sketch": [[round(value, 5) for value in point] for point in self._sketch.tolist()],
        }
        path = Path(self.config.sketch_log)
        path.parent.mkdir(parents=True, exist_ok=True)
        with path.open("a") as handle:
            handle.write(json.dumps(record) + "\n")


def _interrupt(signum, frame) -> None:
    """SIGTERM stops the server as Ctrl-C does (LeRobot's ``serve`` has no other way out)."""
    raise KeyboardInterrupt


def main() -> None:
    """Parse LeRobot's server flags (and PAM's two), check the port, serve with PAM allowed until stopped."""
    require_supported_lerobot()
    register_third_party_plugins()
    cfg = draccus.parse(config_class=PamPolicyServerConfig)
    require_free_port(cfg.host, cfg.port)
    for seam in SERVER_SEAMS:  # LeRobot's own, before any is swapped: a missing one is an error naming it
        seam.resolve()
    supported = [*SUPPORTED_POLICIES.resolve(), "pam"]
    signal.signal(signal.SIGTERM, _interrupt)
    with SUPPORTED_POLICIES.patched(supported), POLICY_SERVER.patched(PamPolicyServer):
        try:
            SERVE.resolve()(cfg)
        except KeyboardInterrupt:
            logging.getLogger("lerobot_pam").info("lerobot-pam-policy-server stopped.")


if __name__ == "__main__":
    main()
