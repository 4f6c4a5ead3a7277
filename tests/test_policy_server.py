"""`lerobot-pam-policy-server` driven by LeRobot's unmodified `robot_client` over loopback, on the simulated
Push-T robot (`pusht_sim`), and the checks it makes before serving (robot features, port)."""

from __future__ import annotations

import json
import logging
import os
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import pytest
from clis import BIN
from drivers import BENCHMARKS
from lerobot.utils.feature_utils import hw_to_dataset_features
from test_e2e import train
from test_policy import tiny_config

sys.path.insert(0, str(BENCHMARKS))  # the benchmark harness: the robot-process helpers the benchmark uses
from harness.robot_processes import default_sigint  # noqa: E402

from lerobot_pam.checkpoints import shipped_checkpoint
from lerobot_pam.datasets import PIXELS
from lerobot_pam.remote_checks import accepts_connections, require_free_port, require_robot_features

RENAME = {"observation.images.top": "observation.image"}  # pusht_sim's camera -> the Push-T checkpoint's
PUSHT_SIM = {"x.pos": float, "y.pos": float, "top": (96, 96, 3)}  # PushTSim.observation_features
STEPS = 30  # control steps each episode runs before the client is stopped
ENV = {
    **os.environ,
    "HF_HUB_OFFLINE": "1",
    "PYTHONWARNINGS": "ignore",
    "OMP_NUM_THREADS": "1",
    "PYTHONFAULTHANDLER": "1",  # a process that has to be aborted prints where each thread was
}


def robot_features(observation_features: dict = PUSHT_SIM) -> dict[str, dict]:
    """What LeRobot's robot_client sends the server at the handshake for a robot with these features."""
    return hw_to_dataset_features(observation_features, "observation", use_video=False)


# ---------------------------------------------------------------------------------- checks


def test_a_keypoint_checkpoint_on_a_camera_robot_names_why_and_the_fix():
    with pytest.raises(ValueError) as error:
        require_robot_features(tiny_config(), robot_features(), {}, "ckpt")
    message = str(error.value)
    assert "needs observation.environment_state (not provided)" in message
    assert "['observation.images.top', 'observation.state']" in message
    assert "serve an image checkpoint" in message


def test_a_camera_under_another_name_gets_the_rename_map_written_out():
    config = tiny_config(images=True)  # observation.image, any size: the server resizes cameras
    with pytest.raises(ValueError, match="--rename_map='" + json.dumps(RENAME) + "'"):
        require_robot_features(config, robot_features(), {}, "ckpt")
    require_robot_features(config, robot_features(), RENAME, "ckpt")


def test_a_state_of_another_size_is_refused():
    three_joints = {"x.pos": float, "y.pos": float, "z.pos": float, "top": (96, 96, 3)}
    sizes = r"observation.state \(checkpoint \(2,\), robot \(3,\)\).*has 3 joints"
    with pytest.raises(ValueError, match=sizes):
        require_robot_features(tiny_config(images=True), robot_features(three_joints), RENAME, "ckpt")


def test_a_port_in_use_is_refused_with_the_fix():
    with socket.socket() as holder:
        holder.bind(("127.0.0.1", 0))
        holder.listen()
        port = holder.getsockname()[1]
        with pytest.raises(SystemExit, match=f"port {port} on 127.0.0.1 is in use.*pick another --port"):
            require_free_port("127.0.0.1", port)
    require_free_port("127.0.0.1", port)  # released: free again


# ---------------------------------------------------------------------------------- history, one robot


class FakeContext:
    """A gRPC call's context as the servicer sees it: the peer's address, and abort raising."""

    def __init__(self, peer: str):
        self._peer = peer

    def peer(self) -> str:
        return self._peer

    def abort(self, code, details):
        raise RuntimeError(f"{code}: {details}")


def pam_server(tmp_path, monkeypatch, n_obs_steps: int = 2):
    """A PamPolicyServer serving a tiny image PAM (no sketch) to pusht_sim, set up as SendPolicyInstructions
    leaves it, without gRPC; client "a" said Ready."""
    import torch

    from lerobot_pam.modeling_pam import PamPolicy
    from lerobot_pam.policy_server import PamPolicyServer, PamPolicyServerConfig
    from lerobot_pam.processor_pam import make_pam_pre_post_processors

    monkeypatch.chdir(tmp_path)  # LeRobot's server logs under ./logs
    config = tiny_config(images=True, use_sketch=False, n_obs_steps=n_obs_steps)
    stats = {
        "observation.state": {"min": torch.zeros(2), "max": torch.full((2,), 400.0)},
        "observation.image": {"mean": torch.zeros(3), "std": torch.ones(3)},
        "action": {"min": torch.zeros(2), "max": torch.ones(2)},
    }
    pre, post = make_pam_pre_post_processors(config, dataset_stats=stats)
    pre.steps[0].rename_map = dict(RENAME)
    server = PamPolicyServer(PamPolicyServerConfig(host="127.0.0.1", port=free_port(), fps=10))
    server.logger = logging.getLogger("test_policy_server")  # LeRobot's does not propagate to caplog
    server.Ready(None, FakeContext("a"))
    server.policy, server.preprocessor, server.postprocessor = PamPolicy(config).eval(), pre, post
    server.lerobot_features, server.actions_per_chunk, server.device = robot_features(), 8, "cpu"
    server.rename_map, server.policy_type = dict(RENAME), "pam"
    return server


def timed(step: int, must_go: bool = False):
    """pusht_sim's observation at control step `step` (the agent 10 px further each step, a brighter frame)."""
    import numpy as np
    from lerobot.async_inference.helpers import TimedObservation

    raw = {"x.pos": 10.0 * step, "y.pos": 5.0 * step, "top": np.full((96, 96, 3), step, np.uint8), "task": ""}
    return TimedObservation(timestamp=time.time(), timestep=step, observation=raw, must_go=must_go)


def record_histories(server) -> dict[int, list]:
    """The normalized states in PAM's queue at each prediction, by the chunk's timestep."""
    seen, predict = {}, server.policy.predict_action_chunk

    def spy(batch, **kwargs):
        chunk = predict(batch, **kwargs)
        seen[server._timestep] = [state.clone() for state in server.policy._queues["observation.state"]]
        return chunk

    server.policy.predict_action_chunk = spy
    return seen


def normalized_state(server, step: int):
    from lerobot.async_inference.helpers import raw_observation_to_observation

    raw = raw_observation_to_observation(
        timed(step).get_observation(), server.lerobot_features, server.policy_image_features
    )
    return server.preprocessor(raw)["observation.state"]


def test_each_chunk_reads_the_observations_of_its_own_control_steps(tmp_path, monkeypatch):
    """Every observation joins the history; PAM replans every n_action_steps (4 here) as select_action does, from
    the frames of the control steps just before (the first chunk repeats its frame, as at an episode's
    start); a history with a gap (a client sending only when low) is refused, naming the flag."""
    import torch

    server = pam_server(tmp_path, monkeypatch)
    seen = record_histories(server)
    assert server._enqueue_observation(timed(0, must_go=True))
    server._predict_action_chunk(timed(0, must_go=True))
    every = server.policy.config.n_action_steps
    assert [server._enqueue_observation(timed(step)) for step in range(1, every)] == [False] * (every - 1)
    assert server._enqueue_observation(timed(every))
    server._predict_action_chunk(timed(every))
    for step, frames in ((0, (0, 0)), (every, (every - 1, every))):
        assert all(
            torch.equal(a, normalized_state(server, b)) for a, b in zip(seen[step], frames, strict=True)
        )
    last = 3 * every  # its previous step never arrives
    for step in range(every + 1, last + 1):
        if step != last - 1:
            server._enqueue_observation(timed(step))
    with pytest.raises(
        ValueError, match=rf"sent observation #{last} without #{last - 1}.*--chunk_size_threshold=1\.0"
    ):
        server._predict_action_chunk(timed(last))
    one = pam_server(tmp_path, monkeypatch, n_obs_steps=1)  # no history to keep: LeRobot's own filter only
    assert one._enqueue_observation(timed(0, must_go=True)) and one._enqueue_observation(timed(1))


class Recorded(logging.Handler):
    """The messages a logger emits (LeRobot's logging set-up can drop pytest's caplog handler)."""

    def __init__(self, logger: logging.Logger):
        super().__init__(logging.DEBUG)
        self.messages: list[str] = []
        logger.addHandler(self)

    def emit(self, record: logging.LogRecord) -> None:
        self.messages.append(record.getMessage())


def test_a_second_robot_is_ignored_while_the_first_is_served(tmp_path, monkeypatch):
    """One robot at a time: the client that said Ready last is served; another's observations are drained
    and dropped and its requests get nothing, logged once; predictions from two threads never mix."""
    import threading

    import torch
    from lerobot.transport import services_pb2

    server = pam_server(tmp_path, monkeypatch)
    log = Recorded(server.logger)
    b = FakeContext("b")
    for _ in range(2):
        assert server.SendObservations(iter([object()]), b) == services_pb2.Empty()
        assert server.GetActions(None, b) == services_pb2.Empty()
    assert server.observation_queue.empty() and not server._history
    assert sum("Ignoring b: this server serves one robot at a time" in r for r in log.messages) == 1
    with pytest.raises(RuntimeError, match="serves another robot"):
        server.SendPolicyInstructions(None, b)
    seen = record_histories(server)
    for step in range(12):  # the history keeps the last n_obs_steps + n_action_steps = 6: steps 6-11
        server._enqueue_observation(timed(step, must_go=True))
    expected = {
        step: [normalized_state(server, frame) for frame in (step - 1, step)] for step in range(7, 12)
    }
    mixed = []

    def predict(steps):
        for step in steps * 10:
            server._predict_action_chunk(timed(step, must_go=True))
            own = all(torch.equal(a, b) for a, b in zip(seen[step], expected[step], strict=True))
            mixed.extend([] if own else [step])

    threads = [threading.Thread(target=predict, args=(steps,)) for steps in ([7, 9, 11], [8, 10])]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert sorted(seen) == [7, 8, 9, 10, 11] and not mixed  # each chunk saw its own two frames
    server.Ready(None, b)  # b connects: b is served from now on, a is not
    assert server._client == "b" and server.GetActions(None, FakeContext("a")) == services_pb2.Empty()


def ready_during(server, peer: str, then) -> None:
    """Make `then()` run just after `peer`'s next call passes the served check: another robot's Ready
    landing between a call's check and its use of the queue, as it can under gRPC's thread pool."""
    begin = server._begin_call

    def begin_then(context):
        served = begin(context)
        if context.peer() == peer:
            server._begin_call = begin  # once
            then()
        return served

    server._begin_call = begin_then


def in_another_thread(function, *args):
    import threading

    result = []
    thread = threading.Thread(target=lambda: result.append(function(*args)))
    thread.start()
    thread.join()
    return result[0]


def test_a_call_begun_before_another_robots_ready_changes_nothing_after_it(tmp_path, monkeypatch):
    """b says Ready while a's calls are under way: a's observation is not queued for b, a's observation
    taken before the Ready is not predicted for anyone, and b's must-go observation that a's stale call
    took from the queue goes back to b, its timestep uncounted (else b would wait forever: its client
    sends the next must-go only after a chunk, and LeRobot skips a timestep it counted as predicted)."""
    import pickle

    from lerobot.transport import services_pb2
    from lerobot.transport.utils import send_bytes_in_chunks

    def stream(obs):
        return send_bytes_in_chunks(pickle.dumps(obs), services_pb2.Observation, silent=True)

    server = pam_server(tmp_path, monkeypatch)
    a, b = FakeContext("a"), FakeContext("b")
    server._enqueue_observation(timed(0, must_go=True))
    server._predict_action_chunk(timed(0, must_go=True))
    assert server.last_processed_obs is not None

    # a's observation passed the check, then b said Ready: it reaches neither the queue nor the history
    ready_during(server, "a", lambda: server.Ready(None, b))
    assert server.SendObservations(stream(timed(17)), a) == services_pb2.Empty()
    assert server._client == "b" and server.observation_queue.empty() and not server._history
    assert server.last_processed_obs is None  # b's observations are never compared with a's

    # a's GetActions passed the check, then b's must-go observation arrived: a takes it, b gets it back
    server.Ready(None, a)  # a reconnects and is served again

    def b_ready_and_must_go():
        server.Ready(None, b)
        in_another_thread(server.SendObservations, stream(timed(0, must_go=True)), b)

    ready_during(server, "a", b_ready_and_must_go)
    reply = server.GetActions(None, a)
    assert pickle.loads(reply.data) == []  # a, no longer served, gets no actions
    assert 0 not in server._predicted_timesteps and server.observation_queue.qsize() == 1
    chunk = pickle.loads(in_another_thread(server.GetActions, None, b).data)
    assert [action.get_timestep() for action in chunk] == list(range(len(chunk))) and chunk  # b's, from 0

    # a took its own observation before b's Ready and predicts after it: nobody gets it
    server.Ready(None, a)
    server._enqueue_observation(timed(9, must_go=True))
    queue, get = server.observation_queue, server.observation_queue.get

    def get_then_b_ready(*args, **kwargs):
        obs = get(*args, **kwargs)
        server.Ready(None, b)
        return obs

    queue.get = get_then_b_ready
    assert pickle.loads(server.GetActions(None, a).data) == []
    assert server.observation_queue.empty() and 9 not in server._predicted_timesteps


def test_a_robot_out_of_actions_is_never_left_waiting(tmp_path, monkeypatch):
    """LeRobot's client flags must-go only on the first observation after its queue runs dry, then repeats
    that timestep until a chunk arrives. When that observation's chunk is lost (here: its prediction
    raises), the next repeat goes to the policy, although LeRobot counted the timestep as predicted, the
    frame is the one it last processed, and PAM's cadence would keep it for the history only."""
    import pickle

    from lerobot.transport import services_pb2

    server = pam_server(tmp_path, monkeypatch)
    server.config.inference_latency = 0.0
    log, a = Recorded(server.logger), FakeContext("a")
    predict = server.policy.predict_action_chunk

    def lose_the_next_chunk():
        def fail(*args, **kwargs):
            server.policy.predict_action_chunk = predict
            raise RuntimeError("the chunk was lost")

        server.policy.predict_action_chunk = fail

    def chunk_steps() -> list[int]:
        return [action.get_timestep() for action in pickle.loads(server.GetActions(None, a).data)]

    server.actions_per_chunk = 3  # fewer than n_action_steps (4): the robot runs dry before PAM replans
    lose_the_next_chunk()  # the robot's very first must-go observation
    assert server._enqueue_observation(timed(0, must_go=True))
    assert server.GetActions(None, a) == services_pb2.Empty()
    assert any("the chunk was lost" in message for message in log.messages)  # LeRobot's error line
    assert server._enqueue_observation(timed(0))  # the same frame again, not must-go: it goes
    assert chunk_steps() == [0, 1, 2]

    assert not server._enqueue_observation(timed(1))  # actions left: PAM's history only, as before
    lose_the_next_chunk()  # dry at 2, before PAM's cadence (every 4 steps) would replan
    assert server._enqueue_observation(timed(2, must_go=True))
    assert server.GetActions(None, a) == services_pb2.Empty()
    server.actions_per_chunk = 8
    assert server._enqueue_observation(timed(2))  # its repeat goes
    assert sum("must go: the robot has run out of actions" in message for message in log.messages) == 2
    steps = chunk_steps()
    assert steps[0] == 2 and len(steps) > 4

    with server._predicted_timesteps_lock:  # dry again, that timestep's prediction under way
        server._predicted_timesteps.add(steps[-1])
    assert not server._enqueue_observation(timed(steps[-1]))  # not predicted twice
    assert server.observation_queue.empty()
    with server._predicted_timesteps_lock:  # dry, its must-go observation waiting in the queue: no alarm
        server._predicted_timesteps.discard(steps[-1])
    assert server._enqueue_observation(timed(steps[-1], must_go=True))
    assert server._enqueue_observation(timed(steps[-1]))  # LeRobot's own rule: the newer frame replaces it
    assert sum("must go: the robot has run out of actions" in message for message in log.messages) == 2


# ---------------------------------------------------------------------------------- over loopback


def free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def launch(cmd: list[str], log: Path, cwd: Path) -> subprocess.Popen:
    """Start `cmd` in `cwd` (LeRobot's server and client write ./logs) with its output in `log`."""
    with log.open("w") as handle:
        return subprocess.Popen(
            cmd, stdout=handle, stderr=subprocess.STDOUT, env=ENV, cwd=cwd, preexec_fn=default_sigint
        )


SWALLOWED = "Exception ignored from cffi callback"  # a KeyboardInterrupt that pymunk's drawing callback ate
# pusht_sim's line at disconnect (LeRobot's client.stop() disconnects the robot first)
DISCONNECTED = "Hz achieved"
# After the robot disconnects, LeRobot's client closes its gRPC channel and joins its action thread; a unary
# call that thread starts as the channel closes can block for good (gRPC Python's close/call race, e.g.
# grpc/grpc#19973 and #43455), and the user's second Ctrl-C ends it. Give LeRobot this long to exit first.
SECOND_CTRL_C_S = 20.0


def stop(
    process: subprocess.Popen, sig: int = signal.SIGINT, timeout: float = 90, log: Path | None = None
) -> int:
    """Signal `process` and wait for it; kill it if it has not exited within `timeout` seconds (the client's
    shutdown took over 30 s once on 2 cores shared with four training and evaluation processes). With the
    process's `log`: signal again when the log shows the interrupt swallowed inside pymunk's cffi drawing
    callback (never while a shutdown is under way, which a second Ctrl-C would cut short), and once, as
    a user would, when the robot disconnected SECOND_CTRL_C_S ago and the client is still joining its action
    thread (gRPC's close/call race, above)."""
    deadline = time.monotonic() + timeout
    text = lambda: log.read_text() if log is not None and log.exists() else ""  # noqa: E731
    seen, disconnected_at, second = text().count(SWALLOWED), None, False
    if process.poll() is None:
        process.send_signal(sig)
    while process.poll() is None and time.monotonic() < deadline:
        try:
            return process.wait(min(2.0, max(0.0, deadline - time.monotonic())))
        except subprocess.TimeoutExpired:
            now, current = time.monotonic(), text()
            if current.count(SWALLOWED) > seen:
                seen = current.count(SWALLOWED)
                process.send_signal(sig)
            if disconnected_at is None and DISCONNECTED in current:
                disconnected_at = now
            if not second and disconnected_at is not None and now - disconnected_at > SECOND_CTRL_C_S:
                second = True
                print(f"{process.args[:3]}: robot disconnected {SECOND_CTRL_C_S:.0f} s ago; a second Ctrl-C")
                process.send_signal(sig)
    if process.poll() is not None:
        return process.returncode
    process.send_signal(signal.SIGABRT)  # PYTHONFAULTHANDLER: every thread's stack into its log
    try:
        process.wait(10)
    except subprocess.TimeoutExpired:
        process.kill()
        process.wait(10)
    stacks = f"; its log ends:\n{log.read_text()[-6000:]}" if log is not None and log.exists() else ""
    raise AssertionError(f"{process.args[:3]} ignored {signal.Signals(sig).name} for {timeout} s{stacks}")


NOISE = "Starting receiver"  # LeRobot's server logs it for every observation received


def tail(log: Path, lines: int = 80) -> str:
    """The last `lines` lines of `log` that say something (LeRobot's per-observation line left out)."""
    kept = [line for line in log.read_text().splitlines() if NOISE not in line]
    return "\n".join(kept[-lines:])


def wait_until(condition, timeout: float, what: str, logs: list[Path]) -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > deadline:
            tails = "\n".join(f"--- {log.parent.name}/{log.name}\n{tail(log)}" for log in logs)
            raise AssertionError(f"timed out after {timeout} s waiting for {what}\n{tails}")
        time.sleep(0.2)


START_S = 240  # a process's start-up (imports, robot, handshake), before its work is timed: 90+ s under load
CLIENT_STARTED = "Action receiving thread starting"  # LeRobot's client, after Ready and the policy setup


def started(process: subprocess.Popen, log: Path, logs: list[Path]) -> None:
    """Wait until LeRobot's client writing `log` is connected and running (or has exited)."""

    def up() -> bool:
        return process.poll() is not None or (log.exists() and CLIENT_STARTED in log.read_text())

    wait_until(up, START_S, f"the client of {log.parent.name} to start", logs)


@dataclass
class Server:
    process: subprocess.Popen
    port: int
    log: Path
    sketch_log: Path
    checkpoint: Path

    def text(self, offset: int = 0) -> str:
        return self.log.read_text()[offset:]

    def chunks(self, offset: int) -> list[int]:
        """Observation timesteps of the chunks served since `offset` (the server's own log line)."""
        marker = "PAM chunk for observation #"
        lines = [line for line in self.text(offset).splitlines() if marker in line]
        return [int(line.split(marker)[1].split(":")[0]) for line in lines]

    def sketches(self, skip: int = 0) -> list[dict]:
        lines = self.sketch_log.read_text().splitlines() if self.sketch_log.exists() else []
        return [json.loads(line) for line in lines[skip:]]


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    """lerobot-pam-policy-server on a free loopback port, with a tiny Push-T image checkpoint to serve."""
    work = tmp_path_factory.mktemp("policy_server")
    checkpoint = train(PIXELS, work / "train", steps=2)
    port = free_port()
    log, sketch_log = work / "server.log", work / "sketches.jsonl"
    process = launch(
        [
            str(BIN / "lerobot-pam-policy-server"),
            "--host=127.0.0.1",
            f"--port={port}",
            "--fps=10",
            f"--rename_map={json.dumps(RENAME)}",
            f"--sketch_log={sketch_log}",
        ],
        log,
        work,
    )
    try:
        wait_until(
            lambda: process.poll() is not None or accepts_connections(port),
            START_S,
            "the server to listen",
            [log],
        )
        assert process.poll() is None, log.read_text()[-3000:]
        yield Server(process, port, log, sketch_log, checkpoint)
    finally:
        stop(process, signal.SIGTERM, log=log)
    assert "lerobot-pam-policy-server stopped." in log.read_text()


def client(
    server: Server,
    work: Path,
    checkpoint: Path | None = None,
    port: int | None = None,
    actions_per_chunk: int = 8,
) -> list[str]:
    """LeRobot's robot_client command for pusht_sim against `server`; the robot's summary goes to `work`."""
    return [
        sys.executable,
        "-m",
        "lerobot.async_inference.robot_client",
        "--robot.type=pusht_sim",
        f"--robot.calibration_dir={work / 'calibration'}",
        f"--robot.summary_path={work / 'summary.json'}",
        f"--server_address=127.0.0.1:{port or server.port}",
        "--policy_type=pam",
        f"--pretrained_name_or_path={checkpoint or server.checkpoint}",
        "--policy_device=cpu",
        f"--actions_per_chunk={actions_per_chunk}",
        "--chunk_size_threshold=1.0",  # every observation: PAM's 2-step history at the control rate
        "--fps=10",
    ]


def run_to_end(command: list[str], cwd: Path) -> subprocess.CompletedProcess:
    """Run `command` (bounded: 120 s) in `cwd`; its stdout and stderr together in `.stdout`."""
    return subprocess.run(
        command,
        check=False,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        timeout=120,
        env=ENV,
        cwd=cwd,
    )


def run_episode(
    server: Server, work: Path, steps: int = STEPS, actions_per_chunk: int = 8
) -> tuple[dict, str]:
    """Run the client until the server has served a chunk for control step `steps`, then stop it with
    Ctrl-C (its only way out). Returns the summary the robot wrote when the client disconnected it and
    the server's log of the run."""
    work.mkdir(exist_ok=True)
    offset, log = len(server.text()), work / "client.log"

    def reached() -> bool:
        return max(server.chunks(offset), default=-1) >= steps

    process = launch(client(server, work, actions_per_chunk=actions_per_chunk), log, work)
    try:
        started(process, log, [log, server.log])
        wait_until(reached, 120, f"a chunk for step {steps}", [log, server.log])
    finally:
        stop(process, log=log)
    text = log.read_text()
    assert DISCONNECTED in text  # LeRobot's shutdown ran: the robot disconnected (and wrote its summary)
    # and LeRobot logged its end, unless the second Ctrl-C ended its join of the hung action thread
    assert "Client stopped" in text or ", in join" in text, text[-3000:]
    return json.loads((work / "summary.json").read_text()), server.text(offset)


@pytest.mark.slow
def test_lerobots_robot_client_runs_an_episode_on_pam(server, tmp_path):
    from lerobot_robot_pam_sim import PushTSim, PushTSimConfig

    seen = len(server.sketches())
    summary, served = run_episode(server, tmp_path / "episode", actions_per_chunk=15)
    # every action went through PushTSim.send_action, which reads the robot's own names (x.pos, y.pos)
    assert summary["actions"] >= STEPS and summary["episodes"][0]["steps"] >= STEPS
    assert ": 15 actions in " in served and "Error in StreamActions" not in served  # PAM's whole horizon
    sketches = server.sketches(seen)
    assert sketches and all(s["names"] == ["x.pos", "y.pos"] and len(s["sketch"]) == 64 for s in sketches)
    robot = PushTSim(PushTSimConfig(calibration_dir=tmp_path / "calibration"))
    robot.connect()
    start = robot.get_observation()  # the scene the client's robot started from (same seed)
    robot.disconnect()
    assert sketches[0]["timestep"] == 0
    assert sketches[0]["sketch"][0] == pytest.approx([start["x.pos"], start["y.pos"]], abs=1e-3)


@pytest.mark.slow
def test_a_client_that_dies_mid_episode_leaves_the_server_ready_for_the_next(server, tmp_path):
    offset, log = len(server.text()), tmp_path / "dying.log"
    dying = launch(client(server, tmp_path), log, tmp_path)
    try:
        started(dying, log, [log, server.log])
        wait_until(lambda: len(server.chunks(offset)) >= 2, 120, "two chunks", [log, server.log])
    finally:
        dying.kill()  # no goodbye: the connection just drops mid-episode
        dying.wait(30)
    summary, _ = run_episode(server, tmp_path / "next", steps=10)
    assert summary["actions"] >= 10 and server.process.poll() is None


@pytest.mark.slow
def test_a_checkpoint_the_robot_cannot_feed_is_refused_at_the_handshake(server, tmp_path):
    offset = len(server.text())
    command = client(server, tmp_path, checkpoint=shipped_checkpoint())  # keypoints: needs environment_state
    output = run_to_end(command, tmp_path).stdout
    assert "Failed to connect to policy server" in output and "INVALID_ARGUMENT" in output
    assert "observation.environment_state (not provided)" in output and "serve an image checkpoint" in output
    assert "Refused the policy instructions" in server.text(offset) and server.process.poll() is None


@pytest.mark.slow
def test_a_client_without_a_server_says_so(server, tmp_path):
    command = client(server, tmp_path, port=free_port())
    output = run_to_end(command, tmp_path).stdout
    assert "Failed to connect to policy server" in output and "Connection refused" in output


@pytest.mark.slow
def test_a_second_server_on_the_port_is_refused(server, tmp_path):
    command = [str(BIN / "lerobot-pam-policy-server"), "--host=127.0.0.1", f"--port={server.port}"]
    result = run_to_end(command, tmp_path)
    assert result.returncode != 0
    assert f"port {server.port} on 127.0.0.1 is in use" in result.stdout and server.process.poll() is None


@pytest.mark.slow
def test_two_robots_at_once_the_last_to_connect_is_served_and_nothing_mixes(server, tmp_path):
    """Two of LeRobot's robot_clients on one server at the same time: the second to say Ready is served
    from then on, the first is ignored (logged), and every chunk the server predicts reads a history
    without a gap (no refusal, no error)."""
    offset = len(server.text())
    first, second = tmp_path / "first", tmp_path / "second"
    first.mkdir(), second.mkdir()
    one = launch(client(server, first), first / "client.log", first)
    two = None
    try:
        started(one, first / "client.log", [first / "client.log", server.log])
        wait_until(
            lambda: len(server.chunks(offset)) >= 2,
            120,
            "the first robot's chunks",
            [first / "client.log", server.log],
        )
        served = len(server.text())
        two = launch(client(server, second), second / "client.log", second)
        logs = [first / "client.log", second / "client.log", server.log]
        started(two, second / "client.log", logs)
        wait_until(lambda: "Ignoring ipv" in server.text(served), 120, "the first robot ignored", logs)
        ignored = len(server.text())  # from here on every chunk is the second robot's
        wait_until(lambda: len(server.chunks(ignored)) >= 3, 120, "the second robot's chunks", logs)
    finally:
        for process, folder in ((one, first), (two, second)):
            if process is not None:
                stop(process, log=folder / "client.log")
    log = server.text(offset)
    assert "this server serves one robot at a time" in log
    assert "Error in StreamActions" not in log and "without #" not in log
    assert json.loads((second / "summary.json").read_text())["actions"] > 0 and server.process.poll() is None
