"""Seizure detector (pure): windowed features, interpretable rules, alarm state machine, per-frame Monitor.

Public API
----------
Monitor(detector_config=None, alarm_config=None) / Monitor.from_settings(settings)
    Per frame: ``events = monitor.frame(signals)``; ``monitor.fault(kind, active, t)``;
    ``monitor.command(name, t, duration_s=None)``; ``monitor.state`` (the trace's ``state`` column);
    ``monitor.trace_fields()`` (state, detector level/kind, rhythmicity, frequency, resolvable band).
Detector(config).update(signals) -> Observation | None
    The windowed front end alone (resampling, features, rules).
step(state, input, now) -> (state, actions), initial_state(config), Fault, Command, AlarmConfig
    The pure alarm state machine (states: docs/contracts.md).
window_features(...), resolvable_band(fps)
    The features of one window; the clonic band a frame rate can resolve.
"""

from .alarm import AlarmConfig, AlarmState, Command, Fault, initial_state, step
from .classifier import KINDS, ClassifierConfig
from .detector import Detector, DetectorConfig, Monitor, Observation
from .features import resolvable_band, window_features

__all__ = [
           "KINDS",
           "AlarmConfig",
           "AlarmState",
           "ClassifierConfig",
           "Command",
           "Detector",
           "DetectorConfig",
           "Fault",
           "Monitor",
           "Observation",
           "initial_state",
           "resolvable_band",
           "step",
           "window_features",
]
