"""Training time per checkpoint, read back from a `lerobot-train` log.

A driver's stage log holds one or more runs of the trainer (`$ <command>` lines from
`runs.run_logged`; a resumed run restarts from the last checkpoint it finds). LeRobot logs, every
`log_freq` steps, the mean update and data time of the steps since its previous log line
(`updt_s:... data_s:...`), and `Checkpoint policy after step N` at each save. The training time to
reach a checkpoint is then the sum of `log_freq * (updt_s + data_s)` over the intervals that
produced its steps: steps a run made after its last checkpoint and redid after a resume count
once, from the run that kept them.

A benchmark paused with SIGSTOP (to time something else on the same cores) shows as one interval
many times slower than its neighbours; an interval over `PAUSE_FACTOR` times the log's median is
counted at the median. Start-up (dataset load, statistics) and checkpoint writes are not in it:
on the Insertion benchmark they added 2-3% to the measured wall time.
"""

from __future__ import annotations

import re
import statistics
from pathlib import Path

PAUSE_FACTOR = 3.0
INTERVAL = re.compile(r"updt_s:([0-9.]+) data_s:([0-9.]+)")
_CHECKPOINT = re.compile(r"Checkpoint policy after step (\d+)")
_LOG_FREQ = re.compile(r"--log_freq=(\d+)")


def interval_times(log: Path) -> tuple[int, dict[int, float]]:
    """(log_freq, {step at the end of an interval: mean seconds per step in it}); later runs win."""
    log_freq, per_step = None, {}
    step = last_checkpoint = 0
    for line in log.read_text(errors="replace").replace("\r", "\n").splitlines():
        if line.startswith("$ "):
            step = last_checkpoint  # a (re)start begins after the last saved checkpoint
            if log_freq is None and (found := _LOG_FREQ.search(line)):
                log_freq = int(found.group(1))
        elif found := INTERVAL.search(line):
            if log_freq is None:
                raise ValueError(f"{log}: a step line precedes any command with --log_freq.")
            step += log_freq
            per_step[step] = float(found.group(1)) + float(found.group(2))
        elif found := _CHECKPOINT.search(line):
            last_checkpoint = int(found.group(1))
    if log_freq is None or not per_step:
        raise ValueError(f"{log} holds no lerobot-train step lines (was the run started with --log_freq?).")
    return log_freq, per_step


def train_seconds(log: Path, steps: list[int]) -> dict[int, float]:
    """Training time (s) to reach each of `steps`. A step inside a logged interval (a checkpoint every 1,180
    steps, a log line every 200) counts that interval's mean for its part of it; a step past the last logged
    interval, by less than --log_freq (a run of 5,900 steps logs last at 5,800), counts the last interval's."""
    log_freq, per_step = interval_times(log)
    median = statistics.median(per_step.values())
    capped = {end: min(seconds, PAUSE_FACTOR * median) for end, seconds in sorted(per_step.items())}
    cumulative, total = {0: 0.0}, 0.0
    for end, seconds in capped.items():
        total += log_freq * seconds
        cumulative[end] = total
    last = max(capped)
    found, missing = {}, []
    for step in steps:
        end = last if last < step < last + log_freq else -(-step // log_freq) * log_freq  # its interval
        start = end - log_freq
        if end not in capped or start not in cumulative:
            missing.append(step)
            continue
        found[step] = round(cumulative[start] + (step - start) * capped[end], 1)
    if missing:
        raise ValueError(f"{log} has no interval holding steps {missing} (log_freq {log_freq}).")
    return found
