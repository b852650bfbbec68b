"""Synthetic road networks: one or two intersections, linked corridor lanes, routes that carry on."""

import numpy as np
import pytest

from kraken.scene import MapFeatureKind
from kraken.synth.roads import MAP_RADIUS, sample_network


@pytest.fixture(scope="module")
def networks():
    return [sample_network(np.random.default_rng(seed)) for seed in range(16)]


def test_most_networks_have_two_intersections(networks):
    two = [net for net in networks if len(net.signalized) == 2]
    assert len(two) >= 10
    for net in two:
        assert {r.junction for r in net.routes} == {0, 1}


def test_feature_ids_unique_and_links_symmetric(networks):
    for net in networks:
        by_id = {f.id: f for f in net.features}
        assert len(by_id) == len(net.features)
        for f in net.features:
            for other in f.exit_lanes:
                assert f.id in by_id[other].entry_lanes
            for other in f.entry_lanes:
                assert f.id in by_id[other].exit_lanes


def test_corridor_lanes_join_end_to_end(networks):
    for net in (n for n in networks if len(n.signalized) == 2):
        by_id = {f.id: f for f in net.features}
        crossing = [(f, by_id[e]) for f in net.features if f.kind == MapFeatureKind.LANE for e in f.exit_lanes]
        ends = [np.linalg.norm(a.points[-1] - b.points[0]) for a, b in crossing]
        assert max(ends) < 1e-6, "a lane's successor starts where it ends"


def test_routes_that_carry_on_find_their_continuation(networks):
    chained = 0
    for net in networks:
        starts = {r.in_key: r for r in net.routes if not r.spur}
        for r in net.routes:
            if r.next_key < 0 or r.bike:
                continue
            chained += 1
            nxt = starts[r.next_key]
            at = (
                np.interp(r.next_offset, nxt.arc, nxt.points[:, 0]),
                np.interp(r.next_offset, nxt.arc, nxt.points[:, 1]),
            )
            assert np.hypot(r.points[-1, 0] - at[0], r.points[-1, 1] - at[1]) < 0.6
    assert chained > 0


def test_map_stays_within_the_radius(networks):
    for net in networks:
        points = np.concatenate([f.points for f in net.features])
        assert np.hypot(points[:, 0], points[:, 1]).max() < MAP_RADIUS + 15.0
        steps = np.concatenate(
            [np.linalg.norm(np.diff(f.points, axis=0), axis=1) for f in net.features if f.kind == MapFeatureKind.LANE]
        )
        assert steps.max() < 0.8
