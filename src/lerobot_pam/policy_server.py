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
import threading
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
    RAW_OBSERVATION_TO_OBSERVATION,
    SERVE,
    SERVER_ACTIONS_PER_CHUNK,
    SERVER_LAST_PROCESSED_OBS,
    SERVER_LEROBOT_FEATURES,
    SERVER_OBSERVATION_QUEUE,
    SERVER_PREDICTED_TIMESTEPS,
    SERVER_PREDICTED_TIMESTEPS_LOCK,
    SERVER_PREPROCESSOR,
    SERVER_SEAMS,
    SUPPORTED_POLICIES,
    require_supported_lerobot,
)

IGNORED_CLIENT_WAIT_S = 0.5  # how long a robot that is not being served waits for its empty reply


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
    (``policy_image_features``), sends every refusal back as a gRPC INVALID_ARGUMENT naming it, and never
    leaves a robot that has run out of actions waiting: its observation then goes to the policy even
    where LeRobot's filter would drop it as predicted already (a chunk that never arrived) or too similar.
    For a PAM checkpoint it also

    * refuses one whose input features the robot does not provide, at the handshake (the client
      logs it and exits), instead of failing on every observation after it;
    * samples as lerobot-rollout's RTC does, and the client gets up to the whole predicted horizon
      (``--actions_per_chunk`` <= 15 at the defaults);
    * gives PAM the observation history ``select_action`` would hold at the control rate: every
      observation received joins it, before LeRobot's filter drops "similar" ones, and each chunk is
      predicted from the observations of the n_obs_steps control steps up to its own. With
      n_obs_steps > 1 that needs every observation (``robot_client --chunk_size_threshold=1.0``), and
      PAM then replans every n_action_steps as ``select_action`` does; a history with a gap (a client
      that sends only when its queue runs low) is refused, naming the flag;
    * serves one robot at a time, as LeRobot's server does, and keeps to it: the client that said
      Ready last is served, another's observations and requests are ignored (logged once), and PAM's
      history, queues and sketch change under one lock, so a reconnect during a call mixes nothing: a
      call begun before another robot's Ready changes nothing after it (its observation is dropped; an
      observation of the new robot that it took from the queue goes back, uncounted, so that robot's
      first must-go observation is never lost), and the new robot's observations are never compared
      with the old one's;
    * logs each chunk's latency and where its sketch ends, and appends the sketch to ``--sketch_log``.
    """

    def __init__(self, config: PamPolicyServerConfig):
        self._pam_lock = threading.RLock()  # PAM's history, queues and sketch: one call at a time
        self._history: dict[int, object] = {}  # timestep -> the newest TimedObservation received for it
        self._client: str | None = None  # the peer that said Ready last: the robot being served
        self._ignored: set[str] = set()  # other peers, each logged once
        self._generation = 0  # how many Readys so far: a call is current while it matches
        self._call = threading.local()  # .generation: the Ready the call this thread serves began under
        self._admitted: list[object] = []  # observations queued since the last Ready (the newest few)
        self._last_chunk_step: int | None = None  # the observation timestep of the last chunk served
        self._served_until: int | None = None  # the timestep of the last action served since the last Ready
        super().__init__(config)
        for seam in (
            SERVER_ACTIONS_PER_CHUNK,
            SERVER_OBSERVATION_QUEUE,
            SERVER_PREDICTED_TIMESTEPS,
            SERVER_PREDICTED_TIMESTEPS_LOCK,
            SERVER_LAST_PROCESSED_OBS,
        ):
            seam.of(self)  # read or reset below: a later LeRobot's rename fails here, not in a call
        self.rename_map: dict[str, str] = {}
        self._sketch: torch.Tensor | None = None  # (P, d_q) decoded path of the chunk being predicted
        self._sketch_names: list[str] | None = None
        self._timestep: int | None = None  # the timestep of the chunk being predicted

    # ------------------------------------------------------------------ one robot at a time

    def Ready(self, request, context):  # noqa: N802  (gRPC method name)
        """LeRobot's reset for a new client; that client is the one served from now on."""
        with self._pam_lock:
            self._client, self._ignored = context.peer(), set()
            self._generation += 1
            return super().Ready(request, context)

    def _reset_server(self) -> None:
        with self._pam_lock:
            super()._reset_server()
            self._history, self._last_chunk_step, self._served_until, self._admitted = {}, None, None, []
            self.last_processed_obs = None  # LeRobot keeps it: the next robot's would be compared with it

    def _begin_call(self, context) -> bool:
        """Whether `context`'s peer is served; the call this thread serves is stamped with the current Ready."""
        with self._pam_lock:
            self._call.generation = self._generation
            return self._served(context)

    def _call_is_current(self) -> bool:
        """Whether the call this thread serves began under the latest Ready (direct calls always are)."""
        generation = getattr(self._call, "generation", None)
        return generation is None or generation == self._generation

    def _return_stale(self, obs) -> None:
        """A call begun before the latest Ready took `obs` from the queue: LeRobot already counted its
        timestep as predicted. Uncount it; and where `obs` is the served robot's (queued since that Ready),
        put it back unless a newer one is waiting, or that robot, whose observation it was, would wait for
        a chunk that never comes (its client sends must-go observations only after receiving one)."""
        self._uncount(obs)
        queue = SERVER_OBSERVATION_QUEUE.of(self)
        if any(admitted is obs for admitted in self._admitted) and queue.empty():
            queue.put_nowait(obs)
        self.logger.info(
            f"Observation #{obs.get_timestep()} was taken by a call begun before the latest Ready"
        )

    def _uncount(self, obs) -> None:
        """Take `obs`'s timestep off LeRobot's predicted set: no chunk came of it."""
        with SERVER_PREDICTED_TIMESTEPS_LOCK.of(self):
            SERVER_PREDICTED_TIMESTEPS.of(self).discard(obs.get_timestep())

    def _served(self, context) -> bool:
        """Whether `context`'s peer is the robot being served (else logged once and ignored)."""
        peer = context.peer()
        if self._client is None or peer == self._client:
            return True
        if peer not in self._ignored:
            self._ignored.add(peer)
            self.logger.warning(
                f"Ignoring {peer}: this server serves one robot at a time, and {self._client} connected last "
                "(start another lerobot-pam-policy-server on another --port for a second robot)."
            )
        return False

    def SendObservations(self, request_iterator, context):  # noqa: N802  (gRPC method name)
        try:
            if not self._begin_call(context):
                for _ in request_iterator:  # drain the stream, so the client's call ends normally
                    pass
                return services_pb2.Empty()
            return super().SendObservations(request_iterator, context)
        finally:
            self._call.generation = None

    def GetActions(self, request, context):  # noqa: N802  (gRPC method name)
        try:
            if not self._begin_call(context):
                time.sleep(IGNORED_CLIENT_WAIT_S)  # as LeRobot's wait for an observation: no busy loop
                return services_pb2.Empty()
            return super().GetActions(request, context)
        finally:
            self._call.generation = None

    # ------------------------------------------------------------------ the observation history

    def _enqueue_observation(self, obs) -> bool:
        """Every observation joins PAM's history (its last n_obs_steps + n_action_steps timesteps); then LeRobot decides
        whether to predict on it. With a history to keep (n_obs_steps > 1) the client sends every
        observation, so PAM replans as select_action does: n_action_steps after the last chunk's
        observation, or when the client's queue has run dry (must_go)."""
        with self._pam_lock:  # against Ready: an observation sent before it is not queued after it
            if not self._call_is_current():
                return False  # the previous robot's, arrived after another said Ready
            self._must_go_when_out_of_actions(obs)
            if self._keeps_for_history_only(obs):
                return False
            queued = super()._enqueue_observation(obs)
            if queued:
                self._admitted = [*self._admitted[-3:], obs]
            return queued

    def _must_go_when_out_of_actions(self, obs) -> None:
        """Mark `obs` must-go when the robot has run out of the actions served to it and no prediction for
        this timestep is under way or waiting in the queue. LeRobot's client flags only the first observation after its queue runs
        dry, and then repeats that timestep (the last action it executed) until a chunk arrives: had that
        one observation's chunk been lost (taken by a call begun before a Ready, a prediction that raised),
        LeRobot would skip every repeat as predicted already or too similar, and PAM's cadence would keep
        each one for the history only, so the robot would wait forever."""
        step = obs.get_timestep()
        if obs.must_go or (self._served_until is not None and step < self._served_until):
            return
        with SERVER_PREDICTED_TIMESTEPS_LOCK.of(self):
            under_way = step in SERVER_PREDICTED_TIMESTEPS.of(self)
        waiting = any(
            queued.get_timestep() == step for queued in list(SERVER_OBSERVATION_QUEUE.of(self).queue)
        )
        if not (under_way or waiting):
            obs.must_go = True
            self.logger.warning(
                f"Observation #{step} must go: the robot has run out of actions and no chunk is under way for it"
            )

    def _keeps_for_history_only(self, obs) -> bool:
        """PAM's history takes `obs`; whether it is not a replanning step (PAM with n_obs_steps > 1)."""
        if not isinstance(self.policy, PamPolicy):
            return False
        config, step = self.policy.config, obs.get_timestep()
        self._history[step] = obs
        keep = config.n_obs_steps + config.n_action_steps  # a replanning window, for late arrivals
        self._history = {kept: o for kept, o in self._history.items() if kept > max(self._history) - keep}
        last = self._last_chunk_step
        return (
            config.n_obs_steps > 1
            and not obs.must_go
            and last is not None
            and step < last + config.n_action_steps
        )

    def _past_observations(self, timestep: int) -> list[dict[str, torch.Tensor]]:
        """The preprocessed observations of the n_obs_steps - 1 control steps before `timestep` (none
        before step 0: an episode's first chunk repeats its first frame, as select_action does)."""
        past = []
        for step in range(max(timestep - self.policy.config.n_obs_steps + 1, 0), timestep):
            if step not in self._history:
                raise ValueError(
                    f"This PAM checkpoint reads {self.policy.config.n_obs_steps} consecutive observations at the "
                    f"control rate, but the robot client sent observation #{timestep} without #{step}, so PAM would "
                    "see an older frame than it was trained on. Run LeRobot's robot_client with "
                    "--chunk_size_threshold=1.0 (it then sends every observation, and PAM replans every "
                    f"n_action_steps={self.policy.config.n_action_steps} as in training and lerobot-eval), or serve "
                    "a checkpoint trained with --policy.n_obs_steps=1."
                )
            features = SERVER_LEROBOT_FEATURES.of(self)
            raw = RAW_OBSERVATION_TO_OBSERVATION.resolve()(
                self._history[step].get_observation(), features, self.policy_image_features
            )
            past.append(SERVER_PREPROCESSOR.of(self)(raw))
        return past

    @property
    def policy_image_features(self):
        """The policy's cameras keyed by the robot's names: LeRobot resizes them before renaming."""
        to_robot = {new: old for old, new in self.rename_map.items()}
        return {to_robot.get(key, key): feature for key, feature in self.policy.config.image_features.items()}

    def SendPolicyInstructions(self, request, context):  # noqa: N802  (gRPC method name)
        """LeRobot's policy loading, with the rename map filled in and the robot's features checked."""
        with self._pam_lock:
            if not self._served(context):
                context.abort(
                    grpc.StatusCode.FAILED_PRECONDITION, "lerobot-pam-policy-server serves another robot"
                )
            return self._send_policy_instructions(request, context)

    def _send_policy_instructions(self, request, context):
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

        Called as lerobot-rollout's RTC engine calls PAM, with no previous chunk to guide onto: PAM's
        history is the observations of the n_obs_steps control steps up to this one (the server never
        calls ``select_action``), and every predicted step from the current one comes back
        (horizon - n_obs_steps + 1, 15 at the defaults), sampled exactly as ``select_action`` samples
        its first n_action_steps.
        """
        if not isinstance(self.policy, PamPolicy):
            return super()._get_action_chunk(observation)
        self.policy.set_observation_history([*self._past_observations(self._timestep), observation])
        self._sketch, predict = None, self.policy.predict_action_chunk
        if self.policy.config.use_sketch:
            chunk, sketch = predict(observation, return_sketch=True, inference_delay=0)
            self._sketch = sketch[0].detach().cpu()
        else:
            chunk = predict(observation, inference_delay=0)
        return chunk[:, : self.actions_per_chunk, :]

    def _predict_action_chunk(self, observation_t):
        """LeRobot's chunk prediction, timed, under the lock; for PAM the chunk is logged and its sketch saved."""
        with self._pam_lock:
            if not self._call_is_current():
                self._return_stale(observation_t)
                return []  # to the robot no longer served, which LeRobot's client reads as no actions
            start, self._timestep = time.perf_counter(), observation_t.get_timestep()
            try:
                chunk = super()._predict_action_chunk(observation_t)
            except Exception:
                self._uncount(observation_t)  # no chunk: the timestep may go again (LeRobot logs the error)
                raise
            self._last_chunk_step = self._timestep
            if chunk:
                self._served_until = chunk[-1].get_timestep()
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
