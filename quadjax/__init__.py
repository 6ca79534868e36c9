"""quadjax: a JAX-vectorised batch simulator and gain tuner for the IAIBSMC quadrotor controllers."""

from quadjax.closed_loop import ClosedLoopState, Scenario
from quadjax.control import ControllerOptions, ControllerState, Gains, make_gains
from quadjax.disturbances import Disturbance, make_disturbance, paper_group
from quadjax.dynamics import PlantState
from quadjax.metrics import METRIC_NAMES, MetricWindows
from quadjax.params import PAPER_VEHICLE, Vehicle
from quadjax.references import Reference, ellipse, hover, spiral
from quadjax.devices import use_all_cores
from quadjax.simulate import SimulationOptions, Timing, make_timing, rollout, simulate_batch, simulate_flat

__all__ = [
    "ClosedLoopState", "ControllerOptions", "ControllerState", "Disturbance", "Gains", "METRIC_NAMES",
    "MetricWindows", "PAPER_VEHICLE", "PlantState", "Reference", "Scenario", "SimulationOptions", "Timing",
    "Vehicle", "ellipse", "hover", "make_disturbance", "make_gains", "make_timing", "paper_group", "rollout",
    "simulate_batch", "simulate_flat", "spiral", "use_all_cores",
]
__version__ = "0.1.0"
