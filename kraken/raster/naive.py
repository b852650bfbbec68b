"""The naive rasterizer: per-feature, per-segment OpenCV calls filling the same channels as
kraken.raster.raster_from_scene. The benchmarks' baseline (tools/bench_raster.py,
tools/bench_featurize.py); not used by the pipeline.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from kraken.raster import rasterize as rz
from kraken.raster.channels import DIRECTION_STEP_RAD, encode_speed_limit, encode_velocity
from kraken.raster.config import RasterConfig, frame_of, xy_to_uv
from kraken.scene import LaneType, MapFeatureKind, ObjectType

__all__ = ["raster_naive"]


def raster_naive(scene, config: RasterConfig):
    """The baseline: per-feature, per-segment OpenCV drawing calls (same channels as ours)."""
    center, angle = frame_of(scene, config)
    size, res, now, rg = config.size, config.resolution, scene.current_time_index, scene.roadgraph
    m = np.zeros((11, size, size), np.uint8)
    vel = np.zeros((6, size, size), np.float32)
    unavailable = rz.lane_unavailable(rg, scene.signals, now, config.unavailable_states)
    lane_px = max(1, int(round(config.lane_width_m / res)))
    for i in range(rg.num_features):
        kind = rg.kind[i]
        uv = xy_to_uv(rg.points.row(i)[:, :2], center, angle, config).tolist()
        if kind == MapFeatureKind.LANE:
            speed = int(encode_speed_limit(rg.speed_limit_mph[i : i + 1], rg.type[i : i + 1] == LaneType.BIKE_LANE)[0])
            avail = 0 if unavailable[i] else 1
            for j in range(len(uv) - 1):
                p0 = (int(uv[j][0]), int(uv[j][1]))
                p1 = (int(uv[j + 1][0]), int(uv[j + 1][1]))
                angle_j = math.atan2(uv[j][1] - uv[j + 1][1], uv[j + 1][0] - uv[j][0])
                code = 1 + round(angle_j / DIRECTION_STEP_RAD) % 255
                cv2.line(m[0], p0, p1, 1)
                cv2.line(m[1], p0, p1, speed)
                cv2.line(m[2], p0, p1, code)
                cv2.line(m[3], p0, p1, avail)
                cv2.line(m[6], p0, p1, 1, lane_px)
        elif kind in (MapFeatureKind.CROSSWALK, MapFeatureKind.SPEED_BUMP, MapFeatureKind.DRIVEWAY):
            ring = [np.array(uv, np.int32).reshape(-1, 1, 2)]
            if kind != MapFeatureKind.DRIVEWAY:
                cv2.polylines(m[4 if kind == MapFeatureKind.CROSSWALK else 5], ring, True, 1)
            cv2.fillPoly(m[6], ring, 1)
        elif kind == MapFeatureKind.STOP_SIGN and len(uv):
            cv2.circle(m[7], (int(uv[0][0]), int(uv[0][1])), int(config.stop_sign_radius_m / res), 1, -1)
    t = scene.tracks
    slots = {ObjectType.VEHICLE: 0, ObjectType.PEDESTRIAN: 1, ObjectType.CYCLIST: 2}
    c, s = math.cos(angle), math.sin(angle)
    for a in range(t.num_tracks):
        k = slots.get(int(t.object_type[a]))
        if k is None or not t.valid[a, now]:
            continue
        ((u, v),) = xy_to_uv(np.array([[t.x[a, now], t.y[a, now]]]), center, angle, config)
        deg = -math.degrees(float(t.heading[a, now]) - angle)  # image rows grow downwards
        box = cv2.boxPoints(((u - 0.5, v - 0.5), (float(t.length[a, now]) / res, float(t.width[a, now]) / res), deg))
        box = np.rint(box).astype(np.int32)
        vx, vy = float(t.vx[a, now]), float(t.vy[a, now])
        cv2.fillConvexPoly(m[8 + k], box, 1)
        cv2.fillConvexPoly(vel[2 * k], box, c * vx + s * vy)
        cv2.fillConvexPoly(vel[2 * k + 1], box, -s * vx + c * vy)
    return m, encode_velocity(vel)
