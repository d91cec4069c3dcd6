"""SpectRL's task specifications as text: routes of reach goals (``baselines.spectrl``), and the
reference's specs of the built-in layouts. No heavy imports: the task parser reads these."""

from __future__ import annotations

import re

from avi_orch.config import ConfigError

# facts §8.1, with Q14 fixed (the last 16-Rooms waypoint is (34, 29)); the ant mazes' (by maze name) with
# their goals' err: 1 on AntMaze (its last goal fixed as Q14: the code's reach(0., 16.) makes 16 the err),
# 0.5 on AntPush and AntFall
REFERENCE_SPECS = {
    "nine-rooms": "9,4 14,9 14,19 19,24 | 9,4 19,4 24,9 24,19 19,24",
    "sixteen-rooms": "9,4 19,4 24,9 24,19 24,29 29,34 | 9,4 19,4 29,4 34,9 34,19 34,29 29,34",
    "AntMaze": "14,2 14,14 0,16",
    "AntPush": "-9.5,9.5 -2,9.5 0,19",
    "AntFall": "8,2.5 8,12.5 8,23 0,27",
}
_POINT = re.compile(r"^(-?\d{1,6}(?:\.\d{1,6})?),(-?\d{1,6}(?:\.\d{1,6})?)$")
MAX_ROUTES, MAX_POINTS = 64, 1024


def parse_routes(text: str) -> list[list[tuple[float, float]]]:
    """``"x,y x,y | x,y"`` as routes of points; ``ValueError`` says what is wrong."""
    routes = []
    for i, part in enumerate(text.split("|"), 1):
        points = []
        for item in part.split():
            m = _POINT.match(item)
            if not m:
                raise ValueError(f"route {i}: {item[:20]!r} is not a point; write x,y with no space, e.g. 9,4")
            points.append((float(m.group(1)), float(m.group(2))))
        if not points:
            raise ValueError(f"route {i} is empty; write points x,y separated by spaces, routes by |")
        routes.append(points)
    if len(routes) > MAX_ROUTES or sum(map(len, routes)) > MAX_POINTS:
        raise ValueError(f"too many goals (at most {MAX_ROUTES} routes and {MAX_POINTS} points)")
    return routes


def spec_of(spec: str, layout_name: str | None) -> str:
    """``spec``, or the reference's for a built-in layout when it is empty; ``ConfigError`` without either."""
    if spec:
        return spec
    if layout_name in REFERENCE_SPECS:
        return REFERENCE_SPECS[layout_name]
    raise ConfigError(f"learner.spec: no reference spec for {layout_name!r}; give the routes, "
                      "e.g. spec = \"9,4 14,9 19,24\"")
