"""Candidate learner changes timed side by side before landing them: each variant is a text patch of
`learner.py` / `losses.py` from a source checkout, loaded as its own module, then an update-only
`lax.scan` (as in update_variants.py), optionally traced (kernels summed as in profile_update.py).

The patches are written against commit c181c28 (before the one-pass / one-sort update landed):
  git worktree add /tmp/kdac_c181 c181c28
  python bench/learner_variants.py --source /tmp/kdac_c181/kdac_jax --trace --out FILE
Variants: `+`-joined parts of current, unstable (unstable sorts), sort_once (one sort of the three
target arrays), flat_adam (optax.flatten), one_pass (commit 259270b's learner.py, given as
--one_pass_file), bf16 (target_dtype), unrollK (scan unroll), all = sort_once+flat_adam+unstable.
Results of 2026-12-13 on an H200: bench/results/2026-12-13-h200-update_variants_*.json.
"""
import argparse
import dataclasses
import pathlib
import sys
import types

import jax
import jax.numpy as jnp

from common import write_results
from update_variants import random_batches, time_updates
from kdac_jax.config import make_config, parse_value

SORT_ONCE = '''        q_sorted = jnp.sort(jnp.concatenate([q_s, q_next_mc], axis=1), axis=-1)
        n = config.mc_samples
        b_s = losses.boltzmann_softmax(q_sorted[:, 1:1 + n], config.eta, axis=1)
        b_next = losses.boltzmann_softmax(q_sorted[:, 1 + n:], config.eta, axis=1)
        return q_sorted[:, 0] - b_s + batch.reward[:, None] + discount[:, None] * b_next
'''
OLD_TARGET = '''        return losses.kl_regularized_target(q_s[:, 0], q_s[:, 1:], q_next_mc, batch.reward,
                                            discount, config.eta)
'''
PATCHES = {
    "unstable": [("losses", "jnp.sort(", "jnp.sort(stable=False, a="),
                 ("learner", "jnp.sort(", "jnp.sort(stable=False, a=")],
    "sort_once": [("learner", OLD_TARGET, SORT_ONCE)],
    "flat_adam": [("learner", "optax.adam(config.actor_lr), optax.adam(config.critic_lr)",
                   "optax.flatten(optax.adam(config.actor_lr)), optax.flatten(optax.adam(config.critic_lr))")],
}


def load(name, source):
    module = types.ModuleType(name)
    exec(compile(source, name, "exec"), module.__dict__)
    return module


def build(source, patch_names, learner_file=None):
    src = {"losses": (source / "losses.py").read_text(),
           "learner": pathlib.Path(learner_file or source / "learner.py").read_text()}
    if "def sort_quantiles" in src["losses"]:
        raise SystemExit(f"{source} already has the landed change: use --source with a checkout of c181c28")
    order = ["sort_once", "flat_adam", "unstable"]  # sort_once text before 'unstable' rewrites sorts
    for p in sorted(patch_names, key=order.index):
        for file, old, new in PATCHES[p]:
            if old not in src[file] and not (p == "unstable" and file == "learner"):
                raise SystemExit(f"patch {p!r} does not apply to {file}.py of {source}: "
                                 "use --source with a checkout of commit c181c28")
            src[file] = src[file].replace(old, new)
    losses = load("losses_variant", src["losses"])
    sys.modules["kdac_jax.losses_variant"] = losses
    src["learner"] = src["learner"].replace("from kdac_jax import losses",
                                            "import kdac_jax.losses_variant as losses")
    return load("learner_variant", src["learner"])


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--source", required=True, type=pathlib.Path,
                   help="the kdac_jax/ folder of a checkout of commit c181c28")
    p.add_argument("--one_pass_file", type=pathlib.Path, default=None,
                   help="learner.py of commit 259270b (for the one_pass variant)")
    p.add_argument("--variants", default="current,unstable,sort_once+unstable,flat_adam,one_pass,all")
    p.add_argument("--updates", type=int, default=1000)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--trace", action="store_true")
    p.add_argument("--label", default="")
    p.add_argument("--set", nargs="*", default=[])
    p.add_argument("--out", default="bench/results/learner_variants.json")
    a = p.parse_args()
    fields = dict(item.split("=", 1) for item in a.set)
    config = make_config({"env": "ant", **{k: parse_value(k, v) for k, v in fields.items()}})
    batches = random_batches(jax.random.PRNGKey(2), a.updates, config.batch_size, 27, 8)
    num_clipped = jnp.int32(int(config.k_start * config.num_quantiles))
    rows = []
    for variant in a.variants.split(","):
        cfg, unroll, learner_file, patches = config, 1, None, []
        for part in variant.split("+"):
            if part == "all":
                patches += ["sort_once", "flat_adam", "unstable"]
            elif part == "bf16":
                cfg = dataclasses.replace(cfg, target_dtype="bfloat16")
            elif part.startswith("unroll"):
                unroll = int(part[len("unroll"):])
            elif part == "one_pass":
                learner_file = a.one_pass_file
            elif part != "current":
                patches.append(part)
        learner = build(a.source, patches, learner_file).make_learner(cfg, 27, 8)
        try:
            row = time_updates(learner, batches, num_clipped, a.repeats, unroll, 25 if a.trace else 0)
        except Exception as err:  # keep the other variants
            rows.append({"variant": variant, "label": a.label, "error": repr(err)[:300]})
            print(f"{a.label} {variant:>28}: ERROR {rows[-1]['error']}", flush=True)
            continue
        rows.append({"variant": variant, "label": a.label, **row})
        busy = (f" busy {row['busy_us_per_update']:.0f} us in {row['launches_per_update']:.0f} launches"
                if a.trace else "")
        print(f"{a.label} {variant:>28}: {row['updates_per_s']:8,.0f} upd/s ({row['us_per_update']:.0f} us)"
              f" compile {row['compile_s']:.1f}s spread {row['spread']:.1%}"
              f" chk {row['critic_checksum']:.4f}{busy}", flush=True)
        for k in row.get("top_kernels", [])[:8]:
            print(f"      {k['share']:6.1%} {k['us'] / a.updates:6.1f} us/upd "
                  f"x{k['launches'] / a.updates:5.1f}/upd {k['name'][:80]}")
    write_results(a.out, rows, "variants")


if __name__ == "__main__":
    main()
