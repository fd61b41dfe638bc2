"""Threshold policies: how long the coordinator waits for local updates in each ADMM iteration.

Pure and synchronous: a policy never reads a clock or a socket; the coordinator tells it what
happened and asks for the next window. Per iteration ``k`` the coordinator calls
``threshold_s(k)`` at broadcast time, ``observe(sample)`` for every measured update (late ones too),
``observe_lost(area, k)`` for a lost one and ``iteration_ended(k)`` after consensus.

Policies are chosen by spec strings (``wait-all``, ``static:0.20``, ``dynamic``,
``dynamic:thr0=0.2,batch=5,alpha=1.27``, ``dynamic:fit_file=fit.json``)::

    from extods.policy import policy_from_spec
    policy = policy_from_spec("static:0.20")

A new policy is a subclass registered by name; the coordinator, the CLI and the experiment sweeps
find it through the registry, so none of them changes. Its constructor's keyword arguments are its
parameters (type hints convert spec values; defaults are listed in error messages)::

    import numpy as np
    from extods.policy import DelaySample, ThresholdPolicy, register_policy

    @register_policy
    class MedianTimesTwo(ThresholdPolicy):
        name = "median2"

        def __init__(self, thr0_s: float = 0.2, factor: float = 2.0) -> None:
            self.thr0_s, self.factor = thr0_s, factor
            self._d_s: list[float] = []

        def threshold_s(self, k: int) -> float:
            return self.factor * float(np.median(self._d_s)) if self._d_s else self.thr0_s

        def observe(self, sample: DelaySample) -> None:
            self._d_s.append(sample.d_s)

    # "median2:factor=3" now works wherever a spec string is accepted, once the module defining
    # the class has been imported.
"""

from extods.policy.base import (
    DelaySample,
    PolicyError,
    ThresholdPolicy,
    available_policies,
    get_policy_class,
    make_policy,
    parse_policy_spec,
    policy_from_spec,
    register_policy,
)
from extods.policy.builtin import BatchUpdate, DynamicThreshold, StaticThreshold, WaitAll, load_fit_file
from extods.policy.guarded import GuardedDynamicThreshold

__all__ = [
    "BatchUpdate",
    "DelaySample",
    "DynamicThreshold",
    "GuardedDynamicThreshold",
    "PolicyError",
    "StaticThreshold",
    "ThresholdPolicy",
    "WaitAll",
    "available_policies",
    "get_policy_class",
    "load_fit_file",
    "make_policy",
    "parse_policy_spec",
    "policy_from_spec",
    "register_policy",
]
