"""An example avi-orch plug-in: ``env.kind = "corridor"`` and ``learner.kind = "cem"``."""
