"""A chunk's metrics as log records: the mean, spread and per-seed values over a run's agents, a
sweep's settings under `<setting>/`, and each setting's own log folder (sweep/<setting>/)."""

import json

import numpy as np

from kdac_jax import config as config_lib
from kdac_jax.metrics_log import MetricsLog
from kdac_jax.files import write_atomic
from kdac_jax.run_dir import setting_dirs, summarize, write_setting_dirs, write_summary


def _over_seeds(metrics: dict, num_seeds: int) -> dict:
    """With several seeds: the mean under each key, plus `<key>/seeds_std` and `<key>/seed_<i>`."""
    if num_seeds == 1:
        return metrics
    out = {}
    for key, values in metrics.items():
        values = np.asarray(values, np.float64)
        finite = values[np.isfinite(values)]
        out[key] = finite.mean() if finite.size else np.nan
        out[f"{key}/seeds_std"] = finite.std() if finite.size else np.nan
        out.update({f"{key}/seed_{i}": v for i, v in enumerate(values)})
    return out


def by_setting(metrics: dict, config) -> dict:
    """A chunk's metrics over its agents: `_over_seeds`; for a sweep, each setting's under
    `<setting>/` (agents m of setting j are j * num_seeds ... (j + 1) * num_seeds - 1)."""
    if not config.is_sweep:
        return _over_seeds(metrics, config.num_seeds)
    seeds, out = config.num_seeds, {}
    for j, setting in enumerate(config.sweep_settings()):
        part = {k: np.reshape(v, -1)[j * seeds:(j + 1) * seeds] for k, v in metrics.items()}
        part = part if seeds > 1 else {k: v[0] for k, v in part.items()}
        label = config_lib.setting_label(setting)
        out.update({f"{label}/{k}": v for k, v in _over_seeds(part, seeds).items()})
    return out


def setting_part(record: dict, label: str, labels) -> dict:
    """One sweep setting's part of a record: its `<label>/` keys unprefixed, plus the keys that
    belong to no setting (env_steps, wall_s, throughput)."""
    prefixes = tuple(f"{other}/" for other in labels)
    return {(k[len(label) + 1:] if k.startswith(f"{label}/") else k): v for k, v in record.items()
            if k.startswith(f"{label}/") or not k.startswith(prefixes)}


class SettingLogs:
    """A sweep's per-setting logs (sweep/<setting>/metrics.jsonl and tb/), each a num_seeds run's."""

    def __init__(self, run_dir, config, earlier: list[dict], resume: bool):
        # a resume records its config once its first chunk trained, as the sweep's config.yaml
        self.dirs = setting_dirs(run_dir, config) if resume else write_setting_dirs(run_dir, config)
        for label, path in self.dirs.items():
            path.mkdir(parents=True, exist_ok=True)  # what the kept part of the sweep's log says
            write_atomic(path / "metrics.jsonl", "".join(
                json.dumps(setting_part(r, label, self.dirs)) + "\n" for r in earlier))
        self.logs = {label: MetricsLog(path) for label, path in self.dirs.items()}

    def write(self, env_steps: int, metrics: dict) -> None:
        for label, log in self.logs.items():
            log.write(env_steps, setting_part(metrics, label, self.logs))

    def summaries(self, records: list[dict], env_steps: int, finished: bool, ended: str) -> dict:
        out = {}
        for label, path in self.dirs.items():
            part = [setting_part(r, label, self.dirs) for r in records]
            out[label] = summarize(path, part, env_steps, finished, ended)
            write_summary(path, out[label])
        return out
