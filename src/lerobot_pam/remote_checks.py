"""What ``lerobot-pam-policy-server`` checks before serving: the port, and the robot against the checkpoint.

- :func:`require_free_port`: gRPC binds with ``SO_REUSEPORT``, so a second server on a port that
  one already holds starts without a word and shares its clients with it. Probed before serving.
- :func:`require_robot_features`: LeRobot's ``robot_client`` sends the robot's observation features
  (``observation.state`` from its ``.pos`` joints, ``observation.images.<camera>``) at the handshake;
  a checkpoint needing others would fail on every observation after it. Refused at the handshake,
  naming both sides and the fix (a ``--rename_map`` for cameras, written out where it can be).

Kept apart from :mod:`lerobot_pam.policy_server`, which imports LeRobot's server (that import opens a
log file under ``./logs`` and configures logging), so these are plain functions to call and test.
"""

from __future__ import annotations

import errno
import json
import socket

from lerobot.utils.constants import OBS_ENV_STATE, OBS_IMAGES, OBS_STATE


def accepts_connections(port: int, host: str = "127.0.0.1") -> bool:
    """True once something listens on (host, port): a started server."""
    try:
        socket.create_connection((host, port), timeout=1).close()
        return True
    except OSError:
        return False


def require_free_port(host: str, port: int) -> None:
    """Exit with the fix if another process holds `host:port` (an address family absent here is skipped)."""
    for family, kind, proto, _, address in socket.getaddrinfo(host, port, type=socket.SOCK_STREAM):
        with socket.socket(family, kind, proto) as probe:
            probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # a port in TIME_WAIT is free
            try:
                probe.bind(address)
            except OSError as error:
                if error.errno != errno.EADDRINUSE:
                    continue  # e.g. no IPv6 here: gRPC binds the addresses it can
                raise SystemExit(
                    f"lerobot-pam-policy-server: port {port} on {host} is in use (another policy server?). "
                    f"Stop the process holding it (`ss -ltnp 'sport = :{port}'` names it) or pick another "
                    "--port, and give the robot client the same one (--server_address=<host>:<port>)."
                ) from error


def missing_robot_features(config, robot_features: dict[str, dict], rename_map: dict[str, str]) -> list[str]:
    """The checkpoint's input features the robot does not provide (its names after `rename_map`), each with
    why: absent, or a state of another size. A camera of any size qualifies (the server resizes it)."""
    provided = {rename_map.get(name, name): feature for name, feature in robot_features.items()}
    problems = []
    for name, feature in config.input_features.items():
        if name not in provided:
            problems.append(f"{name} (not provided)")
        elif name == OBS_STATE and tuple(provided[name]["shape"]) != tuple(feature.shape):
            robot_shape = tuple(provided[name]["shape"])
            problems.append(f"{name} (checkpoint {tuple(feature.shape)}, robot {robot_shape})")
    return problems


def camera_rename(config, robot_features: dict[str, dict], rename_map: dict[str, str]) -> dict[str, str]:
    """A rename map pairing the robot's unused cameras, in order, with the checkpoint's missing ones."""
    provided = {rename_map.get(name, name) for name in robot_features}
    wanted = [name for name in config.image_features if name not in provided]
    spare = [
        name
        for name in robot_features
        if name.startswith(OBS_IMAGES) and rename_map.get(name, name) not in config.image_features
    ]
    return {**rename_map, **dict(zip(spare, wanted))} if wanted and spare else {}


def require_robot_features(
    config, robot_features: dict[str, dict], rename_map: dict[str, str], path: str
) -> None:
    """Raise, naming both sides and the fix, if the robot cannot feed the checkpoint at `path`."""
    problems = missing_robot_features(config, robot_features, rename_map)
    if not problems:
        return
    fixes = []
    if any(problem.startswith(OBS_ENV_STATE) for problem in problems):
        fixes.append(
            f"{OBS_ENV_STATE} (keypoints) reaches a policy from an env only: LeRobot's robot_client sends "
            "the robot's joints and cameras, so serve an image checkpoint"
        )
    cameras = camera_rename(config, robot_features, rename_map)
    if cameras:
        fixes.append(
            f"map the robot's cameras onto the checkpoint's: lerobot-pam-policy-server "
            f"--rename_map='{json.dumps(cameras)}'"
        )
    if any(problem.startswith(f"{OBS_STATE} (checkpoint") for problem in problems):
        fixes.append(
            f"serve a checkpoint trained on this robot (its {OBS_STATE} has "
            f"{robot_features[OBS_STATE]['shape'][0]} joints)"
        )
    fixes = fixes or ["serve a checkpoint trained on this robot's features"]
    renamed = f", renamed by --rename_map={json.dumps(rename_map)}" if rename_map else ""
    raise ValueError(
        f"The checkpoint {path} needs {'; '.join(problems)}, which the robot does not provide (it provides "
        f"{sorted(robot_features)}{renamed}). Fix: {'; or '.join(fixes)}."
    )
