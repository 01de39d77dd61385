"""How a run behaves on a slow device: `train.py FLAGS` in a fresh process, timed to its compile, to
the rate it measures on its first piece and to `--pieces` pieces; then SIGTERM, timed to the exit
(the checkpoint it saves included). One JSON row: compile_s, the estimated and measured seconds per
vectorised step, updates/s of the pieces that ran, stop_s, and the summary's env steps and ending.
  python bench/stop_latency.py --out bench/results/cpu-stop.json -- --env ant --num_envs 64
"""

import argparse
import json
import pathlib
import re
import signal
import subprocess
import sys
import tempfile
import threading
import time

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
from common import write_results  # noqa: E402

ROOT = pathlib.Path(__file__).resolve().parent.parent
ESTIMATE = re.compile(r"about ([0-9.]+) s per vectorised step")
MEASURED = re.compile(r"measured: ([0-9.]+) s per vectorised step here")
COMPILED = re.compile(r"compiled in ([0-9.]+) s")


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", required=True)
    parser.add_argument("--pieces", type=int, default=2, help="pieces to let run before SIGTERM")
    parser.add_argument("--timeout", type=float, default=900)
    parser.add_argument("flags", nargs=argparse.REMAINDER, help="train.py flags, after --")
    args = parser.parse_args()
    flags = [f for f in args.flags if f != "--"]
    out_dir = pathlib.Path(tempfile.mkdtemp(prefix="kdac_stop_"))
    proc = subprocess.Popen([sys.executable, str(ROOT / "train.py"), *flags, "--output_dir",
                             str(out_dir), "--run_name", "run", "--no_progress"],
                            stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True)
    found, lines = {}, []
    start = time.time()

    def read():
        for line in proc.stderr:
            lines.append(line)
            for name, pattern in (("estimated_s_per_step", ESTIMATE), ("measured_s_per_step", MEASURED),
                                  ("compile_s", COMPILED)):
                match = pattern.search(line)
                if match and name not in found:
                    found[name] = float(match.group(1))
                    found[f"{name}_at"] = time.time() - start

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    while "measured_s_per_step" not in found and proc.poll() is None and time.time() - start < args.timeout:
        time.sleep(0.2)
    if "measured_s_per_step" not in found:
        proc.kill()
        sys.exit(f"no measured piece (the run trains whole chunks here, or it failed):\n{''.join(lines[-20:])}")
    time.sleep(max(0.0, (args.pieces - 1) * found["measured_s_per_step"]))
    sent = time.time()
    proc.send_signal(signal.SIGTERM)
    proc.wait(timeout=args.timeout)
    stop_s = time.time() - sent
    reader.join(timeout=5)
    summary = json.loads((out_dir / "run" / "summary.json").read_text())
    records = [json.loads(line) for line in (out_dir / "run" / "metrics.jsonl").read_text().splitlines()]
    row = {"flags": " ".join(flags), **{k: v for k, v in found.items() if not k.endswith("_at")},
           "updates_per_s": records[-1]["training/updates_per_s"] if records else None,
           "stop_s": stop_s, "exit_code": proc.returncode, "env_steps": summary["env_steps"],
           "ended": summary["ended"]}
    write_results(args.out, [row], "stop_latency")


if __name__ == "__main__":
    main()
