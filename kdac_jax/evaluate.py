"""Score and film a run's checkpoint: deterministic episodes with the learner's policy, its
overestimation (Q bias) on them, and a rollout video, as the training run's own evaluation does.

  python -m kdac_jax.evaluate RUN_DIR [--episodes N] [--step S] [--video rollout.gif] [--json out.json]

A sweep's setting folder (RUN_DIR/sweep/<setting>) scores that setting's agents. The notebook
(notebooks/restore_and_evaluate.ipynb) calls the same functions.
"""

import argparse
import ctypes.util
import importlib.util
import json
import math
import os
import pathlib
import sys
import warnings

from kdac_jax.files import atomic_path, write_atomic

GL_LIBRARIES = {"egl": "EGL", "osmesa": "OSMesa"}
"""Headless MuJoCo backends and their libraries, the preferred first."""


def check_gl() -> str | None:
    """Picks MuJoCo's OpenGL backend before anything imports mujoco, and returns a note where
    rendering will not work (else None). Where MUJOCO_GL names a backend whose library is missing,
    rendering is switched off (MUJOCO_GL=disable: MuJoCo would fail at import, before anything
    could be scored). Where MUJOCO_GL is unset and a Linux machine has no display (MuJoCo would try GLFW and print its warnings), a headless backend
    that is installed is chosen (egl, else osmesa); with neither, rendering is switched off."""
    backend = os.environ.get("MUJOCO_GL", "").lower()
    headless = sys.platform.startswith("linux") and not (os.environ.get("DISPLAY")
                                                         or os.environ.get("WAYLAND_DISPLAY"))
    if not backend and headless:
        for name, library in GL_LIBRARIES.items():
            if ctypes.util.find_library(library) is not None:
                os.environ["MUJOCO_GL"] = name
                return None
        os.environ["MUJOCO_GL"] = "disable"
        return ("no display, and neither libEGL nor libOSMesa is installed: MuJoCo rendering is off "
                "(install one, e.g. apt-get install libegl1, or set MUJOCO_GL)")
    library = GL_LIBRARIES.get(backend)
    if library is None or ctypes.util.find_library(library) is not None:
        return None
    os.environ["MUJOCO_GL"] = "disable"  # unset, MuJoCo would try GLFW and print its warnings
    return (f"MUJOCO_GL={backend} but no lib{library} is installed: MuJoCo rendering is off "
            f"(install it, e.g. apt-get install {'libosmesa6' if backend == 'osmesa' else 'libegl1'})")


def _run_of(run_dir) -> tuple[pathlib.Path, str | None]:
    """(the run dir holding the checkpoints, the sweep setting's label or None)."""
    from kdac_jax.run_dir import setting_of

    part = setting_of(run_dir)
    if part is None:
        return pathlib.Path(run_dir), None
    return pathlib.Path(part["sweep_run_dir"]), pathlib.Path(run_dir).name


def score(run_dir, episodes: int | None = None, step: int | None = None,
          seed: int | None = None) -> dict:
    """Scores the checkpoint at `step` (the newest by default): `episodes` deterministic episodes
    per agent (the run's eval_episodes by default), run in parallel, with the training run's
    evaluation (`kdac_jax.evaluation`). The episodes' initial states come from `seed`; without one,
    from the run's own evaluation key at that step, so that with the default episodes the scores
    are the run's logged evaluation at that step (where it evaluated there).

    Returns {"run_dir", "env_steps", "episodes", "agents": [per agent: its name ("seed i", or
    "<setting>, seed i" in a sweep), eval/episode_return, its std over the episodes, eval/q_bias,
    ...]}: one entry per agent of the run, or per seed of a sweep's setting folder.
    """
    import dataclasses

    import jax
    import jax.numpy as jnp
    import numpy as np

    from kdac_jax import checkpoint, config as config_lib, runner
    from kdac_jax.agent import abstract_like, eval_key
    from kdac_jax.trainer import make_train

    episodes = config_lib.int_argument("episodes", episodes, "a positive int", optional=True)
    if episodes is not None and episodes < 1:
        raise config_lib.ConfigError(f"episodes={episodes} is invalid: must be a positive int or None")
    step = config_lib.int_argument("step", step, "a checkpoint's env step (an int)", optional=True)
    seed = config_lib.int_argument("seed", seed, "an int", optional=True)
    source, setting = _run_of(run_dir)
    saved = checkpoint.load_config(source, step)
    step = checkpoint.require_step(source, step)
    runner.use_compilation_cache(saved)  # the run's --compilation_cache_dir has its evaluation
    config = dataclasses.replace(saved, eval_episodes=episodes or saved.eval_episodes).validate()
    trainer = make_train(config)
    carry = checkpoint_learner_part(source, step, config, trainer)
    if seed is None:
        key = eval_key(config, step)
    else:
        keys = [jax.random.fold_in(jax.random.PRNGKey(seed), m) for m in range(config.num_members)]
        key = keys[0] if len(keys) == 1 else jnp.stack(keys)
    # the run's own program: compiled from abstract arguments as the run compiled it (a call with
    # the restored arrays, which are committed to their device, would lower another program)
    metrics = jax.device_get(trainer.compile_evaluate(abstract_like(carry), key)(carry, key))
    labels = [config_lib.setting_label(s) for s in config.sweep_settings()]
    names = [f"{f'{label}, ' if config.is_sweep else ''}seed {i}" for label in labels
             for i in range(config.num_seeds)]
    agents = [{"agent": names[m], **{k: float(np.reshape(v, -1)[m]) for k, v in metrics.items()}}
              for m in range(config.num_members)]
    if setting is not None:
        first = labels.index(setting) * config.num_seeds
        agents = agents[first:first + config.num_seeds]
    return {"run_dir": str(run_dir), "env_steps": int(np.max(carry.env_steps)),
            "episodes": config.eval_episodes, "agents": agents}


def checkpoint_learner_part(run_dir, step: int, config, trainer):
    """The learner's part of the carry at a run's checkpoint (`agent.learner_part`: its networks,
    optimisers and step count, the config's hparams; not the buffer or the envs, which are not
    restored), what the run's compiled evaluation takes."""
    import jax
    import jax.numpy as jnp

    from kdac_jax import checkpoint
    from kdac_jax.agent import initial_key, learner_part, with_hyperparams

    shapes = jax.eval_shape(trainer.init, initial_key(config))
    part = checkpoint.restore_part(run_dir, step, {"train_state": shapes.train_state,
                                                   "env_steps": shapes.env_steps})
    restored = shapes.replace(train_state=part["train_state"], env_steps=jnp.asarray(part["env_steps"]))
    return with_hyperparams(learner_part(restored), config)


def report(scores: dict) -> str:
    """Lines for a person: each agent's return (mean +- std over episodes) and Q bias."""
    lines = [f"{scores['run_dir']} at env step {scores['env_steps']:,}, "
             f"{scores['episodes']} deterministic episodes per agent:"]
    for agent in scores["agents"]:
        bias = agent["eval/q_bias"]
        bias_text = (f"Q bias {bias:.2f} (over {agent['eval/q_bias_states']:.0f} states)"
                     if bias is not None and math.isfinite(bias) else
                     "Q bias n/a (no state had an exact discounted return: no episode ended by "
                     "termination, and every state was too close to the time limit)")
        lines.append(f"  {agent['agent']}: return {agent['eval/episode_return']:.2f} +- "
                     f"{agent['eval/episode_return_std']:.2f}, episode length "
                     f"{agent['eval/episode_length']:.0f}, {bias_text}")
    return "\n".join(lines)


def strict_json(value):
    """`value` with every NaN or infinity as None, so that json.dumps writes strict JSON (null)."""
    if isinstance(value, dict):
        return {k: strict_json(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [strict_json(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


MAX_EPISODES = 10_000
"""Most evaluation episodes per agent (they run in parallel, one env each)."""


def _writable_file(path: str) -> str | None:
    """Why `path` cannot be written as a file (None if it can)."""
    target = pathlib.Path(path)
    if target.is_dir():
        return "it is a directory"
    parent = target.parent if str(target.parent) else pathlib.Path(".")
    if not parent.is_dir():
        return f"its folder {str(parent)!r} does not exist"
    if not os.access(parent, os.W_OK) or (target.exists() and not os.access(target, os.W_OK)):
        return "it is not writable"
    return None


def rollout_frames(run_dir, steps: int = 200, step: int | None = None, seed_index: int = 0,
                   seed: int = 0) -> list:
    """RGB frames [H, W, 3] of one deterministic episode (at most `steps` steps): MuJoCo rendering
    for brax envs (needs MUJOCO_GL=egl or osmesa headless), gymnasium's for `gym:` envs,
    matplotlib for point_mass and cartpole. Raises RuntimeError where rendering is not available."""
    import numpy as np

    from kdac_jax.api import load_policy
    from kdac_jax.envs import make_env
    from kdac_jax.host_envs import make_gym_env

    policy, config = load_policy(run_dir, step, seed_index)
    steps = min(steps, config.time_limit)  # the time limit ends an episode
    if config.host_env:
        env = make_gym_env(config.env, config.time_limit, render_mode="rgb_array")
        obs, _ = env.reset(seed=seed)
        low, high = env.action_space.low, env.action_space.high
        frames = [env.render()]
        for _ in range(steps):
            action = np.asarray(policy(obs[None].astype(np.float32)))[0]
            obs, _, terminated, truncated, _ = env.step(low + 0.5 * (action + 1.0) * (high - low))
            frames.append(env.render())
            if terminated or truncated:
                break
        env.close()
        return frames
    env = make_env(config.env, config.backend)
    states = episode_states(env, policy, steps, seed)
    if config.env in ("point_mass", "cartpole"):
        return [_draw_local(config.env, np.asarray(s.obs)) for s in states]
    try:
        return env.render([s.pipeline_state for s in states], height=240, width=320)
    except Exception as err:  # no OpenGL context on this machine
        raise RuntimeError(f"MuJoCo rendering is not available here ({type(err).__name__}: {err}); "
                           "set MUJOCO_GL=egl on a machine with a GPU driver, or MUJOCO_GL=osmesa "
                           "with OSMesa installed") from None


def episode_states(env, policy, steps: int, seed: int) -> list:
    """The states of one episode of a JAX env (the reset's, then one per step up to and including
    the first that is done, at most `steps` steps), as host arrays, from one compiled program: the
    reset and `steps` steps of `policy` scanned. (Stepping from Python compiles the step twice, the
    reset's state and the stepped one differing in weak types; an MJX step takes seconds to compile.)"""
    import jax
    import numpy as np

    def episode(key):
        def step(state, _):
            state = env.step(state, policy(state.obs[None])[0])
            return state, state

        first = env.reset(key)
        return first, jax.lax.scan(step, first, None, length=steps)[1]

    first, stepped = jax.device_get(jax.jit(episode)(jax.random.PRNGKey(seed)))
    done = np.asarray(stepped.done) > 0.5
    length = int(done.argmax()) + 1 if done.any() else steps
    return [first] + [jax.tree.map(lambda x, i=i: x[i], stepped) for i in range(length)]


def _draw_local(env: str, obs):
    """A small matplotlib picture of a point_mass or cartpole observation."""
    import matplotlib
    import numpy as np

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(2.5, 2.5), dpi=60)
    ax.set_xlim(-2, 2)
    ax.set_ylim(-2, 2)
    ax.set_xticks([])
    ax.set_yticks([])
    if env == "point_mass":
        ax.plot(0, 0, "g+", ms=12)
        ax.plot(obs[0], obs[1], "ro")
    else:  # cartpole: obs = (x, x_dot, theta, theta_dot)
        x, theta = obs[0], obs[2]
        ax.plot([x - 0.3, x + 0.3], [0, 0], "k-", lw=6)
        ax.plot([x, x + np.sin(theta)], [0, np.cos(theta)], "r-", lw=3)
    fig.canvas.draw()
    frame = np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()
    plt.close(fig)
    return frame


def video_writer_missing(path) -> str | None:
    """Why a video cannot be written to `path` with what is installed (None if it can)."""
    suffix = pathlib.Path(path).suffix.lower()
    if suffix not in (".gif", ".mp4"):
        return f"video path {str(path)!r} must end in .gif or .mp4"
    if importlib.util.find_spec("imageio") is None:
        return "saving a video needs imageio: pip install -e '.[notebooks]'"
    if suffix == ".mp4" and importlib.util.find_spec("imageio_ffmpeg") is None:
        return (f"video path {str(path)!r}: MP4 needs imageio-ffmpeg (pip install imageio-ffmpeg); "
                "a .gif needs nothing more")
    return None


def save_video(frames: list, path, fps: int = 20) -> pathlib.Path:
    """Writes `frames` as a GIF that loops for ever (each frame 1000 / fps ms, rounded by the GIF
    format to 10 ms) or an MP4 (needs imageio-ffmpeg too). Written to a temporary file beside
    `path`, then renamed onto it (`files.atomic_path`): a crash mid-write leaves an earlier file at
    `path` whole."""
    why = video_writer_missing(path)
    if why:
        raise ValueError(why)
    import imageio.v2 as imageio
    import imageio.v3 as iio
    import numpy as np

    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as partial:
        if path.suffix.lower() == ".gif":  # the pillow plugin takes milliseconds; loop 0: for ever
            iio.imwrite(partial, np.stack(frames), duration=1000.0 / fps, loop=0)
        else:
            imageio.mimsave(partial, frames, fps=fps)
    return path


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m kdac_jax.evaluate", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("run_dir", help="a run directory made by train.py (or a sweep's setting folder)")
    parser.add_argument("--episodes", type=int, default=None,
                        help="deterministic episodes per agent (default: the run's eval_episodes)")
    parser.add_argument("--step", type=int, default=None, help="checkpoint step (default: newest)")
    parser.add_argument("--seed", type=int, default=None,
                        help="seed of the episodes' initial states (default: the run's own "
                             "evaluation key at that step, which repeats its logged evaluation)")
    parser.add_argument("--video", default=None, metavar="PATH.gif|PATH.mp4",
                        help="also film one episode of the agent --seed_index")
    parser.add_argument("--video_steps", type=int, default=200, help="at most this many steps filmed")
    parser.add_argument("--seed_index", type=int, default=0, help="the agent filmed (multi-seed runs)")
    parser.add_argument("--json", default=None, metavar="PATH", help="also write the scores as JSON")
    args = parser.parse_args(argv)
    gl_note = check_gl()
    if args.video and video_writer_missing(args.video):  # before scoring, not after it
        parser.error(f"--video: {video_writer_missing(args.video)}")
    for name in ("episodes", "video_steps"):
        if getattr(args, name) is not None and getattr(args, name) < 1:
            parser.error(f"--{name} {getattr(args, name)} is invalid: must be >= 1")
    if args.episodes is not None and args.episodes > MAX_EPISODES:
        parser.error(f"--episodes {args.episodes} is invalid: must be <= {MAX_EPISODES:,} "
                     "(the episodes of an agent run in parallel, one env each)")
    if args.seed is not None and not 0 <= args.seed < 2**63:
        parser.error(f"--seed {args.seed} is invalid: must be in [0, 2**63)")
    from kdac_jax.run_dir import replaces_run_file

    for name in ("json", "video"):
        why = getattr(args, name) and (_writable_file(getattr(args, name))
                                       or replaces_run_file(getattr(args, name)))
        if why:
            parser.error(f"--{name} {getattr(args, name)!r} cannot be written: {why}")
    if not (pathlib.Path(args.run_dir) / "config.yaml").is_file():
        print(f"error: {args.run_dir!r} holds no run (no config.yaml)", file=sys.stderr)
        return 2

    from absl import logging as absl_logging

    from kdac_jax import checkpoint, config as config_lib

    absl_logging.set_verbosity(absl_logging.ERROR)  # Orbax's read-only and sharding chatter
    warnings.filterwarnings("ignore", message="Sharding info not provided when restoring")
    if args.video:
        from kdac_jax.run_dir import setting_of

        try:
            saved = config_lib.from_saved(config_lib.load_yaml(pathlib.Path(args.run_dir) / "config.yaml"))
        except config_lib.ConfigError as err:
            print(f"error: {err}", file=sys.stderr)
            return 2
        if saved.is_sweep and setting_of(args.run_dir) is None:
            labels = [config_lib.setting_label(s) for s in saved.sweep_settings()]
            parser.error(f"--video films one agent, but {args.run_dir!r} is a sweep of "
                         f"{len(labels)} settings: pass one setting's folder, e.g. "
                         f"{str(pathlib.Path(args.run_dir) / 'sweep' / labels[0])!r}")
        agents = saved.num_seeds
        if not 0 <= args.seed_index < agents:
            parser.error(f"--seed_index {args.seed_index} is invalid: this run has {agents} "
                         f"seed(s), 0 to {agents - 1}")

    try:
        scores = score(args.run_dir, args.episodes, args.step, args.seed)
    except (checkpoint.CheckpointError, config_lib.ConfigError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    print(report(scores))
    if args.json:
        write_atomic(args.json, json.dumps(strict_json(scores), indent=2, allow_nan=False))
    if args.video:
        if gl_note:
            print(f"note: {gl_note}", file=sys.stderr)
        try:
            frames = rollout_frames(args.run_dir, args.video_steps, args.step, args.seed_index,
                                    args.seed or 0)
            print(f"video: {save_video(frames, args.video)} ({len(frames)} frames)")
        except (RuntimeError, ValueError, checkpoint.CheckpointError) as err:
            print(f"error: {err}", file=sys.stderr)
            return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
