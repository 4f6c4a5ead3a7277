"""``lerobot-pam-policy-server``: LeRobot's async-inference ``PolicyServer``, serving PAM checkpoints.

LeRobot's async inference runs the policy on one machine (``policy_server``, gRPC) and the robot on
another (``robot_client``). Its 0.6.1 server refuses every policy type outside a hard-coded
allow-list (``SUPPORTED_POLICIES``) and never registers third-party plugins. This runs
``lerobot.async_inference.policy_server.serve`` itself, with two module-level names bound
differently for the duration of :func:`main`:

* ``policy_server.SUPPORTED_POLICIES`` -> LeRobot's list plus ``"pam"``;
* ``policy_server.PolicyServer`` -> :class:`PamPolicyServer`, LeRobot's servicer with five methods
  wrapped (each calls LeRobot's own and adds to it, see the class).

Why this is the cleanest mechanism LeRobot 0.6.1 allows: the allow-list is a module global that
``SendPolicyInstructions`` reads at call time, with no parameter or registry to extend it, and
``serve()`` builds its servicer by the module-level name ``PolicyServer``, with no way to pass one
in. Swapping those two names (``unittest.mock.patch.object``, restored on exit) rather than copying
``serve()`` or ``SendPolicyInstructions`` keeps the gRPC service, its thread pool, the observation
filtering, the action timing and every flag exactly LeRobot's, and LeRobot's unmodified
``robot_client`` drives it with ``--policy_type=pam``. ``serve`` is ``draccus.wrap``-ed on
``PolicyServerConfig``; the flags are parsed here into :class:`PamPolicyServerConfig` (LeRobot's
flags plus ``--rename_map`` and ``--sketch_log``) and handed to the undecorated function
(``serve.__wrapped__``, kept by ``functools.wraps``). Plugins are registered before parsing, and
the LeRobot version is checked first (the wrapped methods are those of the supported versions).

The sketch does not travel back to the robot: the reply is a pickled ``list[TimedAction]`` that the
0.6.1 client reads for timestep, timestamp and action only (and rebuilds where chunks overlap), so
anything added to it would reach no caller. The server logs where each chunk's sketch ends and,
with ``--sketch_log``, appends the whole decoded path to a JSON-lines file.

    lerobot-pam-policy-server --host=0.0.0.0 --port=8080 --fps=10 \\
        --rename_map='{"observation.images.top": "observation.image"}' --sketch_log=outputs/sketches.jsonl
"""

from __future__ import annotations

import errno
import json
import logging
import pickle  # nosec: LeRobot's wire format; this server reads exactly what LeRobot's does
import signal
import socket
import time
from dataclasses import dataclass, field
from pathlib import Path
from unittest.mock import patch

import draccus
import grpc
import torch
from lerobot.async_inference import policy_server
from lerobot.async_inference.configs import PolicyServerConfig
from lerobot.async_inference.helpers import RemotePolicyConfig
from lerobot.transport import services_pb2  # type: ignore
from lerobot.utils.constants import OBS_STATE
from lerobot.utils.import_utils import register_third_party_plugins

from lerobot_pam.compatibility import require_supported_lerobot
from lerobot_pam.modeling_pam import PamPolicy
from lerobot_pam.rtc import push_new_observation

RENAME_FLAG_EXAMPLE = """--rename_map='{"observation.images.top": "observation.image"}'"""


@dataclass
class PamPolicyServerConfig(PolicyServerConfig):
    """LeRobot's policy-server flags, plus the two a PAM deployment needs that 0.6.1 cannot send."""

    rename_map: dict[str, str] = field(
        default_factory=dict,
        metadata={"help": "robot feature name -> checkpoint feature name, used when the client sends none "
                          "(LeRobot 0.6.1's robot_client never does)"},
    )
    sketch_log: str | None = field(
        default=None, metadata={"help": "append each chunk's decoded sketch to this JSON-lines file"}
    )


def missing_robot_features(config, robot_features: dict[str, dict], rename_map: dict[str, str]) -> list[str]:
    """The checkpoint's input features the robot does not provide (names after `rename_map`), with
    the reason: absent, or a state of another size. Cameras of any size qualify (the server resizes them)."""
    provided = {rename_map.get(name, name): feature for name, feature in robot_features.items()}
    problems = []
    for name, feature in config.input_features.items():
        if name not in provided:
            problems.append(f"{name} (not provided)")
        elif name == OBS_STATE and tuple(provided[name]["shape"]) != tuple(feature.shape):
            problems.append(f"{name} (checkpoint {tuple(feature.shape)}, robot {tuple(provided[name]['shape'])})")
    return problems


def require_robot_features(config, robot_features: dict[str, dict], rename_map: dict[str, str], path: str) -> None:
    """Raise, naming both sides and the fix, if the robot cannot feed the checkpoint at `path`."""
    problems = missing_robot_features(config, robot_features, rename_map)
    if not problems:
        return
    raise ValueError(
        f"The checkpoint {path} needs {'; '.join(problems)}, which the robot does not provide: it provides "
        f"{sorted(robot_features)}{f' (renamed by {rename_map})' if rename_map else ''}. Serve a checkpoint trained "
        "on this robot's features (keypoint checkpoints need observation.environment_state, which LeRobot's "
        "robot_client never sends), or map the robot's names onto the checkpoint's with "
        f"lerobot-pam-policy-server {RENAME_FLAG_EXAMPLE}."
    )


def require_free_port(host: str, port: int) -> None:
    """Raise if another process holds `host:port`: gRPC binds with SO_REUSEPORT, so a second server
    on the port would start and silently share its clients with the first."""
    for family, kind, proto, _, address in socket.getaddrinfo(host, port, type=socket.SOCK_STREAM):
        with socket.socket(family, kind, proto) as probe:
            probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            try:
                probe.bind(address)
            except OSError as error:
                if error.errno != errno.EADDRINUSE:
                    continue  # e.g. no IPv6 here: gRPC binds the addresses it can
                raise SystemExit(
                    f"lerobot-pam-policy-server: port {port} on {host} is in use (another policy server?). "
                    f"Stop the process holding it (`ss -ltnp 'sport = :{port}'` names it) or pick another --port, "
                    "and give the robot client the same one (--server_address=<host>:<port>)."
                ) from error


class PamPolicyServer(policy_server.PolicyServer):
    """LeRobot's ``PolicyServer``; for a PAM checkpoint it also

    * applies the server's ``--rename_map`` when the client sends none, to the preprocessor (as
      LeRobot does) and to the cameras' lookup before it (``policy_image_features``);
    * refuses a checkpoint whose input features the robot does not provide, at the handshake, as a
      gRPC INVALID_ARGUMENT the client logs, instead of an error on every later observation;
    * keeps PAM's observation history (n_obs_steps) across chunks, as lerobot-rollout's RTC does:
      the server never calls ``select_action``, so each chunk's observation is pushed into it;
    * logs each chunk's latency and where its sketch ends, and appends the sketch to ``--sketch_log``.
    """

    def __init__(self, config: PamPolicyServerConfig):
        super().__init__(config)
        self.rename_map: dict[str, str] = {}
        self._sketch: torch.Tensor | None = None  # (P, d_q) decoded path of the chunk being predicted
        self._sketch_names: list[str] | None = None

    @property
    def policy_image_features(self):
        """The policy's cameras keyed by the robot's names: LeRobot resizes them before renaming."""
        to_robot = {new: old for old, new in self.rename_map.items()}
        return {to_robot.get(key, key): feature for key, feature in self.policy.config.image_features.items()}

    def SendPolicyInstructions(self, request, context):  # noqa: N802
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
        """Check the robot against the checkpoint; remember the sketch's joint names; say the rate."""
        config = self.policy.config
        require_robot_features(config, specs.lerobot_features, self.rename_map, specs.pretrained_name_or_path)
        names = (specs.lerobot_features.get(OBS_STATE) or {}).get("names")
        use_names = config.use_sketch and config.sketch_state_key == OBS_STATE and names
        self._sketch_names = [names[i] for i in config.sketch_dims] if use_names else None
        if config.training_fps and abs(config.training_fps - self.config.fps) > 1e-6:
            self.logger.warning(
                f"This PAM checkpoint was trained at {config.training_fps:g} fps and the server times actions at "
                f"--fps={self.config.fps}: restart it with --fps={config.training_fps:g}."
            )
        if config.training_fps:
            self.logger.info(f"PAM checkpoint trained at {config.training_fps:g} fps: run the robot client "
                             f"with --fps={config.training_fps:g}.")

    def _get_action_chunk(self, observation: dict[str, torch.Tensor]) -> torch.Tensor:
        """PAM's chunk from this observation and the previous chunk's (the history), and its sketch."""
        if not isinstance(self.policy, PamPolicy):
            return super()._get_action_chunk(observation)
        policy = self.policy
        policy._queues = push_new_observation(policy._queues, policy._with_stacked_images(observation))
        self._sketch = None
        if policy.config.use_sketch:
            chunk, sketch = policy.predict_action_chunk(observation, return_sketch=True)
            self._sketch = sketch[0].detach().cpu()
        else:
            chunk = policy.predict_action_chunk(observation)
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
            "timestep": step, "timestamp": observation_t.get_timestamp(), "latency_ms": round(latency_ms, 2),
            "names": self._sketch_names, "sketch": [[round(v, 5) for v in point] for point in self._sketch.tolist()],
        }
        path = Path(self.config.sketch_log)
        path.parent.mkdir(parents=True, exist_ok=True)
        with path.open("a") as handle:
            handle.write(json.dumps(record) + "\n")


def _interrupt(signum, frame) -> None:
    """SIGTERM stops the server as Ctrl-C does (LeRobot's ``serve`` has no other way out)."""
    raise KeyboardInterrupt


def main() -> None:
    require_supported_lerobot()
    register_third_party_plugins()
    cfg = draccus.parse(config_class=PamPolicyServerConfig)
    require_free_port(cfg.host, cfg.port)
    supported = [*policy_server.SUPPORTED_POLICIES, "pam"]
    signal.signal(signal.SIGTERM, _interrupt)
    with (
        patch.object(policy_server, "SUPPORTED_POLICIES", supported),
        patch.object(policy_server, "PolicyServer", PamPolicyServer),
    ):
        try:
            policy_server.serve.__wrapped__(cfg)
        except KeyboardInterrupt:
            logging.info("lerobot-pam-policy-server stopped.")


if __name__ == "__main__":
    main()
