import numpy as np

from avi_orch.envs import RoomsGeometry, builtin_layout
from avi_orch.families.rooms_regions import doorway_edges, doorway_regions, random_regions, room_edges, room_regions
from avi_orch.regions import nearest_edges


def test_nine_rooms_doorways_match_the_reference_table():
    layout = builtin_layout("nine-rooms")
    regions = doorway_regions(layout)
    edges = doorway_edges(layout, regions)
    # facts §1.3, code indices
    assert edges == [[1, 2], [0, 3, 4], [0], [1, 4, 5], [1, 3, 6], [3, 8], [4, 7], [6, 8], []]
    assert regions.regions[0].low == (3.0, 8.0) and regions.regions[0].high == (5.0, 10.0)
    assert regions.regions[8].low == (18.0, 23.0) and regions.regions[8].high == (20.0, 25.0)


def test_sixteen_rooms_has_54_options():
    layout = builtin_layout("sixteen-rooms")
    regions = doorway_regions(layout)
    edges = doorway_edges(layout, regions)
    assert sum(map(len, edges)) == 54
    assert edges[0] == [1, 5, 6] and edges[9] == [7, 8, 4] and edges[18] == []


def test_room_graphs_follow_the_code():
    layout = builtin_layout("nine-rooms")
    for kind in ("full-rooms", "room-centers"):
        regions = room_regions(layout, kind)
        edges = room_edges(layout, regions)
        assert sum(map(len, edges)) == 16
        assert edges[0] == [1] and edges[6] == [5, 10]  # room (1,2) links to the goal door


def test_full_rooms_map_gives_doors_priority():
    layout = builtin_layout("nine-rooms")
    regions = room_regions(layout, "full-rooms")
    # (4, 8) lies on the border of room (0,0) and the start door: the start door wins (Q20)
    assert regions.locate(np.array([[4.0, 8.0], [4.0, 4.0], [19.0, 23.0]])).tolist() == [0, 1, 10]


def test_random_regions_lie_in_free_space_and_keep_the_nearest_neighbour():
    layout = builtin_layout("nine-rooms")
    regions = random_regions(layout, 20, 2.0, seed=0)
    geometry = RoomsGeometry(layout)
    assert len(regions) == 22
    for r in regions.regions[1:-1]:
        corners = np.array([[r.low[0], r.low[1]], [r.high[0], r.high[1]], [r.low[0], r.high[1]], r.centre])
        assert geometry.legal(corners).all()
    edges = nearest_edges(regions, 7)
    assert sum(map(len, edges)) == 21 * 7
    centres = np.array([r.centre for r in regions.regions])
    d = np.linalg.norm(centres[1:] - centres[0], axis=1)
    assert edges[0][0] == 1 + int(np.argmin(d))  # Q8 fix: the start keeps its nearest region
    assert all(0 not in out for out in edges)  # the initial region is never a target
