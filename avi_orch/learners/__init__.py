"""Option learners, by the name a task file gives in ``learner.kind`` (interface: ``learners.base``).

Any learner runs on any family whose spaces it supports. Add one with an entry point in the group
``avi_orch.learners`` or ``LEARNERS.register``.
"""

from avi_orch.learners.base import Learner
from avi_orch.plugins import Registry

LEARNERS: Registry[Learner] = Registry("avi_orch.learners", {
    "ars": "avi_orch.learners.ars:ARS",
    "td3": "avi_orch.learners.td3:TD3Learner",
    "spectrl": "avi_orch.baselines.spectrl:SpectRL",  # with algorithm = "spectrl" only
    "hiro": "avi_orch.baselines.hiro:HIRO",  # with algorithm = "hiro" only
})
