"""A sweep plug-in for the executor tests: the process that runs its first estimate dies (as a
worker killed by the OOM killer or a lost node would); later estimates are the example's."""

import os
from pathlib import Path

from examples.my_estimator import CentroidEstimator


class CrashOnceEstimator(CentroidEstimator):
    name = "crash-once"

    def estimate(self, observation, model):
        marker = Path(os.environ["WALDO_TEST_CRASH_MARKER"])
        if not marker.exists():
            marker.write_text(str(os.getpid()))
            os._exit(3)  # no cleanup, no exception: the process is gone mid-instance
        return super().estimate(observation, model)
