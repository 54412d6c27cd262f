"""A 2-D position sensor of 5 mm for the filters' tests (independent of hippoloc's sensor
models): h(x) = x, its Jacobian the identity, and what the grid start asks of a model."""

import numpy as np


class PositionSensor:
    sensor = "linear"
    dims = 2

    def linearize(self, x):
        return np.asarray(x, float)[:2].copy(), np.eye(2), np.array([0.005, 0.005])

    def h(self, X):                      # the start's grid search
        return np.asarray(X)[..., :2]

    def sigma(self, X):
        return np.full(np.shape(X)[:-1] + (2,), 0.005)
