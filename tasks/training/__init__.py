"""Training the estimator on simulated scenes: the MuJoCo-backed training world and the fixed
validation sets of its learning diagnostics (``tasks.training.world``). ``waldo-bench train``
(``tasks.cli.train``) is the command over it; waldo itself never imports the simulator."""

from tasks.training.world import (
    DECILE_BANDS,
    VALIDATION_SEEDS,
    VALIDATION_SPLITS,
    SimTrainingWorld,
    build_validation_sets,
    default_cache_dir,
    make_sim_world,
)

__all__ = [
    "DECILE_BANDS",
    "VALIDATION_SEEDS",
    "VALIDATION_SPLITS",
    "SimTrainingWorld",
    "build_validation_sets",
    "default_cache_dir",
    "make_sim_world",
]
