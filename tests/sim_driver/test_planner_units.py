"""Planner pieces that need no scene: interpolation, TSRs, and where the arm ends up after a blocked path."""

from __future__ import annotations

import numpy as np

from sim_driver.planner import STEP, TSR_HALF_WIDTHS, IGStrategy, Motion, Roadmap, goal_tsr, interpolate


def test_interpolation_respects_the_step_and_keeps_the_ends() -> None:
    a, b = np.zeros(7), np.array([0.5, -0.3, 0.0, 0.1, 0.0, 0.0, 0.05])
    wp = interpolate(a, b)
    assert np.allclose(wp[0], a) and np.allclose(wp[-1], b)
    assert np.abs(np.diff(wp, axis=0)).max() <= STEP + 1e-12
    assert len(wp) == 26


def test_goal_tsr_is_ten_cm_behind_the_completion() -> None:
    pts = np.array([[0.40, -0.5, 0.3], [0.46, -0.4, 0.5]])
    tsr = goal_tsr(pts)
    assert np.allclose(tsr.centre, [0.56, -0.45, 0.4])
    assert tsr.half_widths == TSR_HALF_WIDTHS
    assert tsr.contains([0.56 + 0.039, -0.45 - 0.099, 0.4 + 0.049])
    assert not tsr.contains([0.56 + 0.041, -0.45, 0.4])
    assert goal_tsr(np.zeros((0, 3))) is None


def test_contact_on_a_path_backs_off_to_the_last_node_and_drops_the_edge() -> None:
    roadmap = Roadmap(obstacles=None)  # type: ignore[arg-type]  # edges are set by hand here
    roadmap.nodes = [np.zeros(7), np.full(7, 0.1), np.full(7, 0.2)]
    for a, b in [(0, 1), (1, 2)]:
        wp = interpolate(roadmap.nodes[a], roadmap.nodes[b])
        roadmap.edges[(a, b)], roadmap.edges[(b, a)] = wp, wp[::-1]
    ig = IGStrategy(np.random.default_rng(0))
    ig.roadmap, ig.node = roadmap, 0
    motion = Motion(roadmap.path_waypoints([0, 1, 2]), "goal", [(0, 1), (1, 2)])
    assert len(motion.waypoints) == 11
    q = ig.finished(motion, reached=8, contact=True)  # waypoint 8 lies on the second edge
    assert ig.node == 1 and np.allclose(q, roadmap.nodes[1])
    assert (1, 2) not in roadmap.edges and (2, 1) not in roadmap.edges and (0, 1) in roadmap.edges
    ig.node = 0
    q = ig.finished(Motion(roadmap.path_waypoints([0, 1]), "goal", [(0, 1)]), reached=5, contact=False)
    assert ig.node == 1
    assert roadmap.shortest_path(0, {1}) == [0, 1] and roadmap.shortest_path(0, {2}) is None
