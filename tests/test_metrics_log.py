"""The run logs: TensorBoard event files that TensorBoard's record format reads back, and no file
held open per log (a sweep of hundreds of settings must not run out of descriptors)."""

import os
import struct
import subprocess
import sys

import numpy as np
import pytest
from tensorboardX.proto import event_pb2
from tensorboardX.record_writer import masked_crc32c

from kdac_jax.metrics_log import MetricsLog, read_metrics


def _events(path) -> list:
    """Every event of a TFRecord file, each frame's two CRCs checked."""
    data, events, at = path.read_bytes(), [], 0
    while at < len(data):
        header = data[at:at + 8]
        assert struct.unpack("I", data[at + 8:at + 12])[0] == masked_crc32c(header)
        size = struct.unpack("Q", header)[0]
        body = data[at + 12:at + 12 + size]
        assert struct.unpack("I", data[at + 12 + size:at + 16 + size])[0] == masked_crc32c(body)
        events.append(event_pb2.Event.FromString(body))
        at += 16 + size
    return events


def test_scalars_are_written_as_valid_tensorboard_events(tmp_path):
    log = MetricsLog(tmp_path)
    log.write(100, {"training/critic_loss": 0.5, "eval/episode_return": np.float32(3.25)})
    log.write(200, {"training/critic_loss": float("nan"), "eval/episode_return": 4.0})
    [event_file] = list((tmp_path / "tb").iterdir())
    assert event_file.name.startswith("events.out.tfevents.")
    events = _events(event_file)
    assert events[0].file_version == "brain.Event:2"
    scalars = [(e.step, v.tag, v.simple_value) for e in events[1:] for v in e.summary.value]
    assert scalars == [(100, "training/critic_loss", 0.5), (100, "eval/episode_return", 3.25),
                       (200, "eval/episode_return", 4.0)]  # a NaN is logged as null, not plotted
    assert [r["training/critic_loss"] for r in read_metrics(tmp_path)] == [0.5, None]


def test_hundreds_of_logs_fit_a_small_descriptor_limit():
    # one log per setting of a 300-setting sweep, in a process allowed 64 open files
    code = """
import resource, sys, tempfile, pathlib
resource.setrlimit(resource.RLIMIT_NOFILE, (64, 64))
from kdac_jax.metrics_log import MetricsLog, read_metrics
root = pathlib.Path(tempfile.mkdtemp())
for i in range(300):
    (root / str(i)).mkdir()
logs = [MetricsLog(root / str(i)) for i in range(300)]
for step in (10, 20):
    for i, log in enumerate(logs):
        log.write(step, {"eval/episode_return": float(i)})
assert all(len(read_metrics(root / str(i))) == 2 for i in range(300))
print("ok")
"""
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                          env={**os.environ, "JAX_PLATFORMS": "cpu"})
    assert proc.returncode == 0 and proc.stdout.strip() == "ok", proc.stderr[-2000:]


@pytest.mark.skipif(not os.path.isdir("/proc/self/fd"), reason="counts descriptors through /proc")
def test_a_log_holds_no_descriptor_between_writes(tmp_path):
    for i in range(20):
        (tmp_path / str(i)).mkdir()
    before = len(os.listdir("/proc/self/fd"))
    logs = [MetricsLog(tmp_path / str(i)) for i in range(20)]
    for log in logs:
        log.write(1, {"training/actor_loss": 1.0})
    assert len(os.listdir("/proc/self/fd")) == before
