"""gymnasium's passive environment checker, made safe for a first ``reset`` that raises.

gymnasium 1.4's ``PassiveEnvChecker`` marks its reset check as done *before* calling the
environment, so when that first reset raises (a bad option), the next good reset goes unchecked
and the first ``step`` then fails inside the checker with "cannot unpack non-iterable NoneType
object" (it compares the step's data with the reset data it never got). Both environments are
registered with gymnasium's checker off and this one in its place (``tasks.register_envs``), so
a user who fixes an option and resets again gets a working environment, checked as usual.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
from gymnasium.envs.registration import EnvSpec, WrapperSpec
from gymnasium.wrappers import PassiveEnvChecker

__all__ = ["ResetSafeEnvChecker", "CHECKER_WRAPPER_SPEC"]


class ResetSafeEnvChecker(PassiveEnvChecker):
    """``PassiveEnvChecker`` whose first-reset check counts only once a reset has succeeded."""

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Any, dict[str, Any]]:
        if self.checked_reset:
            return self.env.reset(seed=seed, options=options)
        try:
            return super().reset(seed=seed, options=options)
        except BaseException:
            self.checked_reset = False  # nothing was checked: check the next reset instead
            raise

    def step(self, action: Any) -> tuple[Any, Any, bool, bool, dict[str, Any]]:
        if not self.checked_reset:
            # no reset has succeeded: the environment itself says "call reset() first"
            return self.env.step(action)
        return super().step(action)

    # gymnasium's Wrapper declares spec as a plain attribute
    @property
    def spec(self) -> EnvSpec | None:  # type: ignore[override]
        # the spec a plain wrapper records (this wrapper in additional_wrappers), not the upstream
        # checker's, which would re-enable gymnasium's checker on gym.make(env.spec)
        return gym.Wrapper.spec.fget(self)  # type: ignore[attr-defined]


#: How ``gym.register`` adds the checker (after gymnasium's own wrappers).
CHECKER_WRAPPER_SPEC = WrapperSpec(
    name="ResetSafeEnvChecker", entry_point="tasks.envs.checker:ResetSafeEnvChecker", kwargs={}
)
