"""Environment families, by the name a task file gives in ``env.kind`` (interface: ``families.base``).

Add one with an entry point in the group ``avi_orch.families`` or ``FAMILIES.register``.
"""

from avi_orch.families.base import Family
from avi_orch.plugins import Registry

FAMILIES: Registry[Family] = Registry("avi_orch.families", {
    "rooms": "avi_orch.families.rooms:RoomsFamily",
    "ant": "avi_orch.families.ant:AntFamily",
})
