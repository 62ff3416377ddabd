"""Shared fixtures of the controller core tests: a known linear lifted system (no ROS)."""

from __future__ import annotations

import numpy as np
import pytest

from evie_controller.plant import LiftedPlant
from evie_model.lifted import LiftedModel, lift

DT = 0.01
Y0 = np.array([3.0e-3, 0.0, -0.12, 0.0])
U0 = 0.45


def known_system(feedthrough: float = 0.4, seed: int = 1):
    """Latent (A, B, C, D) of a stable 4th-order system with a thrust and a force input.

    A has known eigenvalues (a lightly damped mode and two fast real ones) in a random
    well-conditioned basis; thrust reaches height with a positive DC gain.
    """
    rng = np.random.default_rng(seed)
    r, th = 0.985, 0.09
    Ad = np.zeros((4, 4))
    Ad[:2, :2] = r * np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
    Ad[2, 2], Ad[3, 3] = 0.8, 0.6
    T = np.eye(4) + 0.3 * rng.standard_normal((4, 4))
    A = T @ Ad @ np.linalg.inv(T)
    B = rng.standard_normal((4, 2)) * np.array([0.01, 0.02])
    C = np.eye(4) + 0.2 * rng.standard_normal((4, 4))
    D = np.zeros((4, 2))
    D[2, 0] = feedthrough  # Fg responds to the pump at once
    # Scale so a thrust step of 1 N moves the height by +5 mm at steady state.
    dc = (C @ np.linalg.solve(np.eye(4) - A, B) + D)[0, 0]
    B[:, 0] *= 5e-3 / dc
    return A, B, C, D


def lifted_model(A, B, C, D) -> LiftedModel:
    """The known system as evie_model's LiftedModel (feedthrough form)."""
    return lift(A, B, C, D, dt=DT, u0=np.array([U0, 0.0]), y0=Y0, feedthrough=True)


def lifted_plant(A, B, C, D) -> LiftedPlant:
    """Its thrust channel, as the controller designs on it."""
    return LiftedPlant.from_lifted(lifted_model(A, B, C, D))


def run_loop(law, system, steps: int, force: float = 0.0, x0=None, delay: int = 1):
    """Latent truth in closed loop with an exact 'observer'.

    ``delay = 1``: the model input of sample k is the previous command (the observer's
    convention), so the estimate is the true output. ``delay = 0``: the command sent at k is
    the model input of k, and the estimate carries the previous command's feedthrough (what
    the observer publishes). Returns the true heights and the commands.
    """
    A, B, C, D = system
    x = np.zeros(4) if x0 is None else x0
    heights, thrusts = [], []
    u_prev = law.thrust
    for _ in range(steps):
        X = Y0 + C @ x + D[:, 0] * (u_prev - U0)
        u = law.update(X).thrust
        u_model = u_prev if delay else u
        heights.append(Y0[0] + C[0] @ x + D[0, 0] * (u_model - U0))
        thrusts.append(u)
        x = A @ x + B @ np.array([u_model - U0, force])
        u_prev = u
    return np.array(heights), np.array(thrusts)


@pytest.fixture
def system():
    """Latent (A, B, C, D) of the known system."""
    return known_system()


@pytest.fixture
def plant(system):
    """Its lifted thrust channel."""
    return lifted_plant(*system)


@pytest.fixture
def make_system():
    return known_system


@pytest.fixture
def model(system):
    """The known system as a LiftedModel."""
    return lifted_model(*system)


@pytest.fixture
def make_plant():
    return lifted_plant


@pytest.fixture
def loop():
    return run_loop
