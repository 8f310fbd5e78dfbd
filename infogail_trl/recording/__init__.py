"""Recording demonstrations by hand: a person drives a highway-env task in a pygame window.

Example:
    >>> from infogail_trl.recording import DriverInput
    >>> DriverInput().step()  # no key held: no acceleration, no steering
    (0.0, 0.0)
"""

from infogail_trl.recording.human import (
    ACCEL_RAMP,
    DRIVING_KEYS,
    STEER_RAMP,
    DriverInput,
    HumanRecorder,
    HumanSession,
    Ramp,
    record_human,
    record_human_with_options,
)

__all__ = [
    "ACCEL_RAMP",
    "DRIVING_KEYS",
    "STEER_RAMP",
    "DriverInput",
    "HumanRecorder",
    "HumanSession",
    "Ramp",
    "record_human",
    "record_human_with_options",
]
