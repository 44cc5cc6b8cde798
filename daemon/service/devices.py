"""The rig's devices as the running daemon holds them: the camera threads' cameras and, in hardware sync, the
trigger board (docs/trigger-protocol.md gives the order they are armed in)."""

from __future__ import annotations

import logging
from collections.abc import Sequence

from mocapd.daemon.core.config import CaptureConfig
from mocapd.daemon.core.errors import DeviceError, MocapError
from mocapd.drivers.camera import TriggerMode
from mocapd.drivers.trigger import PulseStream, TriggerBoard

from .capture import CameraThread

log = logging.getLogger(__name__)


class Devices:
    """The cameras of ``threads`` and the trigger ``board`` (None in software sync or a replay), set as
    ``capture`` says, in ``trigger_mode`` (by default external with a board, free-running without; a camera node's
    cameras are wired to a board it does not hold). :meth:`open` opens them all or none; :meth:`close` closes
    whatever is open."""

    def __init__(
        self,
        threads: Sequence[CameraThread],
        board: TriggerBoard | None,
        capture: CaptureConfig,
        *,
        trigger_mode: TriggerMode | None = None,
    ):
        self.threads, self.board, self._capture = threads, board, capture
        self._trigger_mode = trigger_mode or (TriggerMode.EXTERNAL if board is not None else TriggerMode.FREE_RUN)
        self.pulses: PulseStream | None = None
        """The board's pulses, once it is open."""

    def open(self) -> None:
        """Open the board (subscribing to its pulses), then configure and open each camera in its trigger mode.
        DeviceError when one cannot be opened, or when a camera's frames are named otherwise than its calibrated
        camera; nothing is left open then."""
        cfg = self._capture
        try:
            if self.board is not None:
                self.board.open()
                self.pulses = self.board.subscribe()
            for t in self.threads:
                t.camera.configure(
                    exposure_us=cfg.exposure_us,
                    gain_db=cfg.gain_db,
                    rate_hz=cfg.rate_hz,
                    trigger_mode=self._trigger_mode,
                )
                t.camera.open()  # armed before the trigger starts
                t.lost = False
                if t.camera.camera_id != t.camera_id:
                    raise DeviceError(
                        f"{t.camera.url}: its frames are named {t.camera.camera_id!r}, not "
                        f"{t.camera_id!r} as the calibration's camera in its place "
                        "(mocapd.drivers.registry.camera_for_url names them)"
                    )
        except BaseException:
            self.close()
            raise

    def start_trigger(self) -> None:
        """Arm the board and start its pulses (after the cameras and their threads)."""
        if self.board is not None:
            self.board.arm()
            self.board.start()

    def stop_trigger(self) -> None:
        """Stop the board's pulses, if it was opened (a failure is logged: the daemon is stopping)."""
        if self.pulses is not None:
            try:
                self.board.stop()
            except MocapError as e:
                log.warning("trigger: %s", e)

    def close(self) -> None:
        for t in self.threads:
            t.camera.close()
        if self.pulses is not None:
            self.pulses.close()
        if self.board is not None:
            self.board.close()
