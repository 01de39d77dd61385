"""Where the time of a training chunk goes: steady-state rate, then a device trace of whole chunks with
the GPU kernels summed by name (busy time, launches per gradient update, the largest kernels).

  python bench/profile_update.py --env ant --num_envs 64 --updates_per_env_step 64 --out FILE
Uses `jax.profiler.trace(create_perfetto_trace=True)`, whose Chrome-format trace jaxlib writes itself
(no TensorBoard needed); the raw trace is kept under --trace_dir for Perfetto / chrome://tracing.
"""

import argparse
import collections
import gzip
import json
import pathlib
import re
import tempfile
import time

import jax

from common import (add_set_argument, block, compiled_chunk, set_overrides, steady_chunks, timed_compile,
                    write_results)
from kdac_jax.config import make_config
from kdac_jax.trainer import make_train


def kernel_summary(trace_file: pathlib.Path, num_updates: int, top: int, op_names=None) -> dict:
    """Sums the trace's device-stream events by name; `num_updates` divides the launch count.
    `op_names` (HLO instruction -> op_name metadata, `hlo_op_names`) attributes each kernel to the
    named scope and operation it came from."""
    events = json.loads(gzip.decompress(trace_file.read_bytes()))["traceEvents"]
    process, thread = {}, {}
    for e in events:
        if e.get("ph") == "M" and e.get("name") == "process_name":
            process[e["pid"]] = e["args"]["name"]
        if e.get("ph") == "M" and e.get("name") == "thread_name":
            thread[(e["pid"], e["tid"])] = e["args"]["name"]
    lanes = collections.defaultdict(lambda: [0, 0.0])
    kernels = collections.defaultdict(lambda: [0, 0.0])
    scopes = collections.defaultdict(lambda: [0, 0.0])
    samples = []
    first, last = float("inf"), 0.0
    for e in events:
        if e.get("ph") != "X":
            continue
        proc, lane = process.get(e["pid"], "?"), thread.get((e["pid"], e["tid"]), "?")
        lanes[f"{proc} | {lane}"][0] += 1
        lanes[f"{proc} | {lane}"][1] += e.get("dur", 0.0)
        if re.search(r"gpu|device", proc, re.I) and re.search(r"stream", lane, re.I):
            kernels[e["name"]][0] += 1
            kernels[e["name"]][1] += e.get("dur", 0.0)
            scope = _scope(e.get("args", {}), e["name"], op_names or {})
            scopes[scope][0] += 1
            scopes[scope][1] += e.get("dur", 0.0)
            if len(samples) < 20:
                samples.append(e)
            first, last = min(first, e["ts"]), max(last, e["ts"] + e.get("dur", 0.0))
    busy_us = sum(d for _, d in kernels.values())
    launches = sum(c for c, _ in kernels.values())
    ranked = sorted(kernels.items(), key=lambda kv: -kv[1][1])[:top]
    return {"device_busy_us": busy_us, "device_span_us": last - first if launches else 0.0,
            "launches": launches, "launches_per_update": launches / max(num_updates, 1),
            "busy_us_per_update": busy_us / max(num_updates, 1),
            "lanes": {k: {"events": c, "us": d} for k, (c, d) in sorted(lanes.items())},
            "top_kernels": [{"name": k[:160], "launches": c, "us": d, "share": d / max(busy_us, 1e-9)}
                            for k, (c, d) in ranked],
            "scopes": [{"scope": k, "launches": c, "us": d, "share": d / max(busy_us, 1e-9)}
                       for k, (c, d) in sorted(scopes.items(), key=lambda kv: -kv[1][1])],
            "sample_events": samples}


SCOPES = ("actor_update", "critic_update", "target_update", "bellman_target", "replay_sample",
          "replay_insert", "env_step", "adam", "target_critic_pass", "target_sort_boltzmann",
          "online_critic", "quantile_loss", "evaluate")
"""The named scopes of the learner, agent and trainers (jax.named_scope)."""


def hlo_op_names(hlo_text: str) -> dict[str, str]:
    """HLO instruction name -> its op_name metadata, from a compiled program's text; each name also
    under its kernel spelling ('.' and '-' as '_'), which is how the trace names fused kernels."""
    names = {}
    for match in re.finditer(r"^\s*(?:ROOT\s+)?%?([\w.\-]+) = .*?op_name=\"([^\"]*)\"", hlo_text, re.M):
        names[match.group(1)] = match.group(2)
        names[re.sub(r"[.\-]", "_", match.group(1))] = match.group(2)
    return names


def _op_name(args: dict, kernel: str, op_names: dict) -> str:
    """The op_name of the instruction an event ran: its hlo_op (outside command buffers), else its
    kernel name (fusions: 'input_reduce_fusion_6' or 'sort_93_0' for instruction sort.93)."""
    for name in (args.get("hlo_op", ""), kernel, re.sub(r"_\d+$", "", kernel)):
        if name in op_names:
            return op_names[name]
    return ""


def _scope(args: dict, kernel: str = "", op_names=None) -> str:
    """'innermost named scope[ (grad)]: operation' of an event, from its instruction's op-name
    metadata when known, else from the event's own arguments ('?' if no scope is found)."""
    op_name = _op_name(args, kernel, op_names or {})
    text = op_name or " ".join(str(v) for v in args.values())
    found = [(text.rfind(s), s) for s in SCOPES if s in text]
    if not found:
        return "?" if not op_name else f"?: {op_name.rsplit('/', 1)[-1]}"
    scope = max(found)[1]
    if not op_name:
        return scope
    grad = " (grad)" if "transpose(" in op_name else ""
    return f"{scope}{grad}: {op_name.rsplit('/', 1)[-1]}"


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--env", default="ant")
    parser.add_argument("--num_envs", type=int, default=64)
    parser.add_argument("--updates_per_env_step", type=int, default=64)
    parser.add_argument("--chunk_env_steps", type=int, default=20)
    parser.add_argument("--seconds", type=float, default=10.0, help="steady-state timing budget")
    parser.add_argument("--profiled_chunks", type=int, default=2)
    parser.add_argument("--top", type=int, default=30)
    parser.add_argument("--label", default="", help="names this variant in the results")
    add_set_argument(parser, "further config fields, e.g. num_quantiles=8 (paper sizes otherwise)")
    parser.add_argument("--trace_dir", default=None, help="where the raw trace goes (a temp dir if unset)")
    parser.add_argument("--out", default="bench/results/profile_update.json")
    args = parser.parse_args()
    config = make_config(dict(env=args.env, num_envs=args.num_envs, total_steps=100_000_000,
                              update_ratio=args.updates_per_env_step / args.num_envs,
                              log_every=args.chunk_env_steps * args.num_envs,
                              **set_overrides(args.set)))
    setup, t = {}, time.perf_counter()
    trainer = make_train(config)
    setup["make_train_s"] = time.perf_counter() - t
    t = time.perf_counter()
    carry = block(trainer.init(jax.random.PRNGKey(0)))
    setup["init_s"] = time.perf_counter() - t  # compiling it, and the (tiny) run
    warmup, setup["warmup_compile_s"] = timed_compile(trainer.warmup, carry)
    t = time.perf_counter()
    carry = block(warmup(carry))
    setup["warmup_run_s"] = time.perf_counter() - t
    chunk, compile_s = compiled_chunk(trainer, carry)
    carry, _, chunks, run_s = steady_chunks(chunk, carry, args.seconds)
    updates_per_chunk = config.chunk_env_steps * config.updates_per_env_step
    updates_per_s = chunks * updates_per_chunk / run_s

    trace_dir = pathlib.Path(args.trace_dir or tempfile.mkdtemp(prefix="kdac_trace_"))
    with jax.profiler.trace(str(trace_dir), create_perfetto_trace=True):
        for _ in range(args.profiled_chunks):
            carry, _ = block(chunk(carry))
    trace_file = next(trace_dir.rglob("perfetto_trace.json.gz"))
    op_names = hlo_op_names(chunk.program.as_text())
    summary = kernel_summary(trace_file, args.profiled_chunks * updates_per_chunk, args.top, op_names)
    row = {"label": args.label, "env": args.env, "num_envs": args.num_envs,
           "updates_per_env_step": config.updates_per_env_step, "compile_s": compile_s, **setup,
           "updates_per_s": updates_per_s, "us_per_update": 1e6 / updates_per_s, **summary}
    print(f"{args.label}: {updates_per_s:,.0f} updates/s = {1e6 / updates_per_s:.0f} us/update; "
          f"device busy {summary['busy_us_per_update']:.0f} us/update in "
          f"{summary['launches_per_update']:.0f} launches; chunk compile {compile_s:.1f} s, setup "
          + ", ".join(f"{k} {v:.1f}" for k, v in setup.items()), flush=True)
    for k in summary["top_kernels"][:12]:
        print(f"  {k['share']:6.1%} {k['us'] / max(args.profiled_chunks * updates_per_chunk, 1):7.1f} us/upd"
              f" x{k['launches']:6d}  {k['name'][:90]}")
    per_update = max(args.profiled_chunks * updates_per_chunk, 1)
    for k in summary["scopes"][:40]:
        print(f"  {k['us'] / per_update:7.1f} us/upd {k['share']:6.1%} x{k['launches'] / per_update:6.1f}"
              f"  {k['scope']}")
    write_results(args.out, [row], "profile_update")


if __name__ == "__main__":
    main()
