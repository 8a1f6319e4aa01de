# ruff: noqa: ANN204 - diagnostic plugins (docs/design-decisions.md), kept to be rerun
"""waldo variants for the sensor-noise probe, loaded as sweep plugins
(``bench.probes.noise_variants:WaldoEq3``, run from the repository root): the depth check off,
or at three times its tolerance. Not methods the project ships; each patches nothing outside its
own worker process.

    waldo-bench sweep --methods waldo,bench.probes.noise_variants:WaldoEq3 --deciles all \\
        --per-decile 3 --depth-noise 0,0.5 --no-pick --no-rerun --workers 1 --out runs/noise12/a
    waldo-bench sweep --methods bench.probes.noise_variants:WaldoTol3 (the same flags) --out runs/noise12/b
"""
import waldo.pipeline as pipeline
from waldo.config import preset
from waldo.pipeline import WaldoEstimator
from waldo.verification import consistency_tolerance_mm


class WaldoEq3(WaldoEstimator):
    """waldo with plain Eq. 3 as the fit score (no depth check)."""

    def __init__(self):
        super().__init__(preset("waldo").replace(**{"pipeline.fit_score": "eq3"}), seed=0)
        self.name = "waldo-eq3"


class WaldoTol3(WaldoEstimator):
    """waldo with the depth check's tolerance tripled (in this worker process: run it in a sweep of its own)."""

    def __init__(self):
        pipeline.consistency_tolerance_mm = lambda d: 3.0 * consistency_tolerance_mm(d)
        super().__init__("waldo", seed=0)
        self.name = "waldo-tol3"
