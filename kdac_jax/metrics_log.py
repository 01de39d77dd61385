"""Run logs: one JSON object a line (metrics.jsonl) and TensorBoard event files (tb/)."""

import json
import math
import os
import pathlib
import socket
import struct
import time

import numpy as np

from kdac_jax.files import write_atomic


def _plain(value):
    value = float(np.asarray(value))
    return value if math.isfinite(value) else None


class EventFile:
    """A TensorBoard event file that holds no open file and no thread between writes: each write
    appends its framed records (TFRecord: length, masked CRC-32C, data, masked CRC-32C) and closes
    the file, so a sweep of any number of settings keeps no descriptor per setting open."""

    def __init__(self, folder):
        folder = pathlib.Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        self.path = folder / (f"events.out.tfevents.{int(time.time())}.{socket.gethostname()}."
                              f"{os.getpid()}.{time.monotonic_ns()}")
        from tensorboardX.proto import event_pb2

        self._event = event_pb2.Event
        self._append([self._event(wall_time=time.time(), file_version="brain.Event:2")])

    def add_scalars(self, step: int, scalars: dict) -> None:
        from tensorboardX.summary import scalar

        now = time.time()
        self._append([self._event(wall_time=now, step=step, summary=scalar(tag, value))
                      for tag, value in scalars.items()])

    def _append(self, events) -> None:
        from tensorboardX.record_writer import masked_crc32c

        frames = []
        for event in events:
            data = event.SerializeToString()
            header = struct.pack("Q", len(data))
            frames += [header, struct.pack("I", masked_crc32c(header)), data,
                       struct.pack("I", masked_crc32c(data))]
        with open(self.path, "ab") as file:
            file.write(b"".join(frames))
            file.flush()
            os.fsync(file.fileno())


class MetricsLog:
    """Appends namespaced scalars (`training/...`, `eval/...`) keyed by `env_steps`.

    Each record is one line written and flushed whole, so a crash can leave at most a partial last
    line, which `read_metrics` skips. No file stays open between records (see `EventFile`).
    """

    def __init__(self, run_dir, tensorboard: bool = True):
        self.path = pathlib.Path(run_dir) / "metrics.jsonl"
        self.path.touch()
        self._tb = EventFile(pathlib.Path(run_dir) / "tb") if tensorboard else None

    def write(self, env_steps: int, metrics: dict) -> dict:
        record = {"env_steps": int(env_steps), **{k: _plain(v) for k, v in metrics.items()}}
        with open(self.path, "a") as file:
            file.write(json.dumps(record) + "\n")
            file.flush()
            os.fsync(file.fileno())
        if self._tb is not None:
            self._tb.add_scalars(int(env_steps), {k: v for k, v in record.items()
                                                  if k != "env_steps" and v is not None})
        return record


class WandbLog:
    """The same records sent to a Weights & Biases run (`wandb_project`), keyed by env step. The run
    id is kept in the run dir's `wandb_id`, so that a resumed run continues the same W&B run
    (W&B drops the records a resume writes again, at steps it already holds)."""

    ID_FILE = "wandb_id"

    def __init__(self, run_dir, project: str, config: dict):
        import wandb

        run_dir = pathlib.Path(run_dir)
        id_path = run_dir / self.ID_FILE
        run_id = id_path.read_text().strip() if id_path.is_file() else None
        self._run = wandb.init(project=project, name=run_dir.name, dir=str(run_dir), config=config,
                               id=run_id, resume="allow")
        if run_id is None:
            write_atomic(id_path, self._run.id)

    def write(self, record: dict) -> None:
        self._run.log({k: v for k, v in record.items() if k != "env_steps" and v is not None},
                      step=record["env_steps"])

    def close(self):
        self._run.finish()


def incomplete_tail(run_dir) -> int:
    """Bytes after the last newline of a run's metrics.jsonl: an unfinished line (0 if none)."""
    path = pathlib.Path(run_dir) / "metrics.jsonl"
    if not path.is_file():
        return 0
    data = path.read_bytes()
    return len(data) - (data.rfind(b"\n") + 1)


def read_metrics(run_dir, on_bad_line=None) -> list[dict]:
    """The records of a run's metrics.jsonl, in order: JSON objects with an integer `env_steps`.

    Any other line is skipped; `on_bad_line(line_number, reason)` (1-based) is called for each one
    except an incomplete last line, which is what a crash mid-write leaves.
    """
    records = []
    path = pathlib.Path(run_dir) / "metrics.jsonl"
    if not path.exists():
        return records
    data = path.read_bytes()
    lines = data.split(b"\n")
    complete = len(lines) - 1  # the part after the last newline is an unfinished line
    for number, raw in enumerate(lines, 1):
        if not raw.strip():
            continue
        try:
            record = json.loads(raw.decode("utf-8"))
            ok = isinstance(record, dict) and isinstance(record.get("env_steps"), int)
            reason = "not a JSON object with an integer env_steps"
        except (UnicodeDecodeError, json.JSONDecodeError) as err:
            ok, reason = False, f"not a JSON line ({type(err).__name__})"
        if ok:
            records.append(record)
        elif on_bad_line is not None and number <= complete:
            on_bad_line(number, reason)
    return records
