"""Controllers as plug-ins (issue 24): what decides each robot's torques from its error.

A controller is built from the scenario's robots, formation, period and `[controller]`
settings, and at every sample turns the shifted errors e~ (Na, 5), the places ahead
(H + 1, Na, 5), the places' nominal torques (Na, 2) and the weights into a
`ControlDecision`. The team layer (`sim.separation`) and the obstacle filter
(`sim.safety`) act on its inputs afterwards, whichever controller it is.

A new controller is one module with a class of this shape and one line in `CONTROLLERS`.
"""

from __future__ import annotations

from concurrent.futures import Executor
from typing import Protocol

import numpy as np

from sim.controller import ControlDecision, ControllerSettings, TeamController
from sim.formation import Formation
from sim.kanayama import KanayamaController
from sim.lqr import LqrController
from sim.robot import RobotParams
from sim.sdp import Weights


class Controller(Protocol):
    formation: Formation
    """The formation whose places it drives the robots to (replaced by a formation change)."""

    def __init__(
        self,
        params: RobotParams,
        formation: Formation,
        period: float,
        settings: ControllerSettings = ...,
        executor: Executor | None = None,
    ) -> None: ...

    def decide(
        self, e_tilde: np.ndarray, places_ahead: np.ndarray, u_place: np.ndarray, weights: Weights
    ) -> ControlDecision: ...

    def solves(self, e_tilde: np.ndarray, places_ahead: np.ndarray, u_place: np.ndarray, weights: Weights) -> bool:
        """Whether it gives every robot its own input at these weights (no fallback)."""
        ...

    def close(self) -> None: ...


CONTROLLERS: dict[str, type[Controller]] = {
    "paper": TeamController,  # the paper's robust moving-horizon H-infinity law (32)
    "kanayama": KanayamaController,
    "lqr": LqrController,
}
"""`[controller] kind` -> the controller."""


def build_controller(
    params: RobotParams, formation: Formation, period: float, settings: ControllerSettings, executor: Executor | None
) -> Controller:
    return CONTROLLERS[settings.kind](params, formation, period, settings, executor)
