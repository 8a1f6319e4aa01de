"""The training command's two fixed validation sets (seeds 900001 / 900002), built once per probe
configuration and pickled under runs/probe/ (several minutes each): shared by the probes."""
import pickle
from pathlib import Path

from tasks.cli.train import _default_cache_dir, build_validation_sets
from waldo.train.data import DataConfig


def cached_validation_sets(tag: str, size: int, cfg):  # noqa: ANN001, ANN201 - a probe helper
    cache = Path(f"runs/probe/valsets_{tag}.pkl")
    if cache.is_file():
        return pickle.loads(cache.read_bytes())
    sets = build_validation_sets(size, str(_default_cache_dir()), 40, 640, 480, None, DataConfig(batch_size=8), cfg)
    cache.parent.mkdir(parents=True, exist_ok=True)
    cache.write_bytes(pickle.dumps(sets))
    return sets
