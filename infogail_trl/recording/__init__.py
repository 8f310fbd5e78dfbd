"""Recording demonstrations by hand: a person drives a highway-env task in a pygame window.

Example:
    >>> from infogail_trl.recording import DriverInput
    >>> DriverInput().step()  # no key held: no acceleration, no steering
    (0.0, 0.0)
"""

from infogail_trl.recording import human
from infogail_trl.recording.human import *  # noqa: F403

__all__ = list(human.__all__)
