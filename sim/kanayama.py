"""Baseline: the nominal tracking law of Kanayama et al. (`sim.tracking`) for every robot.

The law the paper's controller falls back on, used alone: no model of the parameter
uncertainty, no horizon, no weights. What the robust law is compared against first.
"""

from __future__ import annotations

from concurrent.futures import Executor

import numpy as np

from sim.controller import ControlDecision, ControllerSettings
from sim.formation import Formation
from sim.robot import RobotParams
from sim.sdp import Weights
from sim.tracking import fallback_torques


class KanayamaController:
    def __init__(
        self,
        params: RobotParams,
        formation: Formation,
        period: float,
        settings: ControllerSettings | None = None,
        executor: Executor | None = None,
    ) -> None:
        self.params, self.formation, self.period = params, formation, period

    def decide(
        self, e_tilde: np.ndarray, places_ahead: np.ndarray, u_place: np.ndarray, weights: Weights
    ) -> ControlDecision:
        u = fallback_torques(self.params, self.period, places_ahead[0], e_tilde, u_place)
        return ControlDecision.of_law(u, u_place)

    def solves(self, e_tilde: np.ndarray, places_ahead: np.ndarray, u_place: np.ndarray, weights: Weights) -> bool:
        return True  # the weights are not used

    def close(self) -> None:
        pass
