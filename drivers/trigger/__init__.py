"""The serial trigger board: its protocol, host driver and firmware (``firmware/``, C for an ATmega328P).

Consumers use :class:`TriggerBoard` (open a URL, ``arm()``, ``start()``) and :meth:`TriggerBoard.subscribe`,
which gives a :class:`PulseStream` of :class:`Pulse` records; see docs/trigger-protocol.md for the wire protocol.
"""

from .board import BoardRefused, RunSummary, TriggerBoard, TriggerSettings, TriggerStats
from .clock import ClockMapper
from .protocol import PROTOCOL_VERSION
from .pulses import Pulse, PulseStream

__all__ = [
    "PROTOCOL_VERSION",
    "BoardRefused",
    "ClockMapper",
    "Pulse",
    "PulseStream",
    "RunSummary",
    "TriggerBoard",
    "TriggerSettings",
    "TriggerStats",
]
