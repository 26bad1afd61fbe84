"""Clusters of not-yet-mapped boundary points (the paper's set Z), in fixed arrays."""

from __future__ import annotations

import numpy as np


class ClusterSet:
    """Up to ``max_clusters`` clusters of at most ``capacity`` points (x1, x2, weight),
    each with the ray it was read along when known: ``rays`` (origin x1, x2, heading;
    nan: unknown) and ``sensors`` (the sensor's index, -1: unknown)."""

    def __init__(self, max_clusters: int, capacity: int, radius_m: float) -> None:
        self.points = np.zeros((max_clusters, capacity, 3))
        self.rays = np.full((max_clusters, capacity, 3), np.nan)
        self.sensors = np.full((max_clusters, capacity), -1, np.int64)
        self.count = np.zeros(max_clusters, np.int64)
        self.last_step = np.full(max_clusters, -1, np.int64)
        self.radius_m = radius_m
        self._slot_index = np.arange(capacity)

    def add(self, point: np.ndarray, weight: float, step: int,
            ray: tuple[float, float, float] | None = None, sensor: int = -1) -> int:
        """Insert the point into the cluster with most neighbours within R (or a new one),
        with the ray ``(origin x1, x2, heading)`` of sensor ``sensor`` it was read along.

        Returns the index of the cluster that received it.
        """
        filled = self._slot_index[None, :] < self.count[:, None]
        d = np.hypot(self.points[:, :, 0] - point[0], self.points[:, :, 1] - point[1])
        neighbours = np.sum(filled & (d <= self.radius_m), axis=1)
        best = int(np.argmax(neighbours))
        if neighbours[best] == 0 or self.count[best] >= self.points.shape[1]:
            empty = np.flatnonzero(self.count == 0)
            best = int(empty[0]) if len(empty) else int(np.argmin(self.last_step))
            self.count[best] = 0
        self.points[best, self.count[best]] = (point[0], point[1], weight)
        self.rays[best, self.count[best]] = ray if ray is not None else np.nan
        self.sensors[best, self.count[best]] = sensor
        self.count[best] += 1
        self.last_step[best] = step
        return best

    def take(self, index: int) -> np.ndarray:
        """The cluster's points (n, 3), removing the cluster."""
        pts = self.points[index, : self.count[index]].copy()
        self.count[index] = 0
        return pts

    def drop_oldest(self, index: int, n: int) -> None:
        """Forget the ``n`` oldest points of a cluster."""
        c = int(self.count[index])
        n = min(n, c)
        self.points[index, : c - n] = self.points[index, n:c]
        self.rays[index, : c - n] = self.rays[index, n:c]
        self.sensors[index, : c - n] = self.sensors[index, n:c]
        self.count[index] = c - n

    def expire(self, step: int, max_age_steps: int) -> None:
        """Drop clusters that received no point for ``max_age_steps``."""
        stale = (self.count > 0) & (step - self.last_step > max_age_steps)
        self.count[stale] = 0

    @property
    def n_active(self) -> int:
        return int(np.count_nonzero(self.count))
