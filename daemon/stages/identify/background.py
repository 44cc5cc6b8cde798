"""Identification off the frame path (issue 22): the subject's identification from nothing
(:class:`.acquire.SubjectIdentifier`, 10–20 ms of Python for 40 markers) in a worker process of its own, so that the
processing worker keeps publishing every frame set while a subject is acquired.

:class:`Identifiers` hands the points of one frame to the identifier and gives its labels back later, tagged with
what was asked: :class:`InProcess` at once (the offline commands and the tests, where every frame set waits for its
labels and the result is the same for the same frames), :class:`InWorker` from ``python -m`` this module, one
request at a time, under the normal scheduler (its work is behind the frame path's, never before it), its answer
taken :data:`DELAY_FRAMES` frame sets after the question. The pipeline (:class:`.pipeline.MarkerPipeline`) takes it
on to the frame it has reached by tracking the frames in between again.
"""

from __future__ import annotations

import dataclasses
import importlib
import logging
import time
from typing import Any, Protocol

import numpy as np

from mocapd.daemon.core import realtime, worker
from mocapd.daemon.stages.model.markerset import MarkerSet
from mocapd.daemon.stages.model.subject import Subject

from .acquire import Identification, SubjectIdentifier

log = logging.getLogger(__name__)

NAME = "the identification worker"
DELAY_FRAMES = 4
"""A worker's answer is taken this many frame sets after its question: at 200 Hz 20 ms, about what an
identification of 40 markers takes on one core (10-20 ms), so that the processing stage seldom waits for it."""


@dataclasses.dataclass(frozen=True, eq=False)
class Ask:
    """Identify ``points_mm`` (N, 3) mm (NaN rows: left out), for the frame the asker calls ``tag``."""

    tag: Any
    points_mm: np.ndarray


@dataclasses.dataclass(frozen=True, eq=False)
class Answer:
    """The labels of :class:`Ask` ``tag``, found in ``seconds`` of the identifier's time."""

    tag: Any
    found: Identification
    seconds: float


class Identifiers(Protocol):
    """What the pipeline needs of an identifier: one question at a time."""

    busy: bool
    """An :class:`Ask` is out and not answered yet (:meth:`ask` refuses another)."""
    delay_frames: int
    """The frame sets after a question in which its answer is taken (0: in the question's own)."""

    def ask(self, question: Ask) -> None:
        """Start identifying; ValueError when :attr:`busy`."""

    def answer(self, wait_s: float = 0.0) -> Answer | None:
        """The answer to the question out, once there is one, waiting up to ``wait_s`` for it (then no longer
        :attr:`busy`); else None."""

    def use(self, subject: Subject) -> None:
        """Identify ``subject`` from now on (a question out is answered first, and its answer dropped)."""

    def close(self) -> None: ...


class InProcess:
    """A :class:`SubjectIdentifier` called at once: :meth:`answer` has the labels as soon as :meth:`ask` returns."""

    def __init__(self, markerset: MarkerSet, subject: Subject):
        self.markerset = markerset
        self.identifier = SubjectIdentifier(markerset, subject)
        self._answer: Answer | None = None
        self.busy = False
        self.delay_frames = 0

    def use(self, subject: Subject) -> None:
        self.identifier, self._answer, self.busy = SubjectIdentifier(self.markerset, subject), None, False

    def ask(self, question: Ask) -> None:
        if self.busy:
            raise ValueError("identifier: a question is out already")
        start = time.perf_counter()
        found = self.identifier.process(question.points_mm)
        self._answer, self.busy = Answer(question.tag, found, time.perf_counter() - start), True

    def answer(self, wait_s: float = 0.0) -> Answer | None:
        answer, self._answer, self.busy = self._answer, None, False
        return answer

    def close(self) -> None:
        pass


class InWorker:
    """A :class:`SubjectIdentifier` in a worker process (this module run with ``python -m``), under the normal
    scheduler: :meth:`ask` sends the points and returns, :meth:`answer` looks for the reply without waiting. The
    worker starts without making anyone wait (a fresh interpreter: seconds); until it is ready it is :attr:`busy`
    (:meth:`ready` waits for it). It may start with no subject (None), to be told of one (:meth:`use`) before it is
    asked. :class:`~mocapd.daemon.core.worker.WorkerLost` when the worker has gone or could not start."""

    def __init__(self, markerset: MarkerSet, subject: Subject | None):
        self.process, self.link = worker.spawn(__name__)
        realtime.normal(self.process.pid)  # spawned by a real-time process: behind the frame path
        self._starting, self._out = True, False
        self.delay_frames = DELAY_FRAMES
        try:
            self._send((markerset, subject))
        except BaseException:
            self.close()
            raise

    @property
    def busy(self) -> bool:
        return self._starting and not self.ready(0.0) or self._out

    def ready(self, timeout_s: float = worker.START_TIMEOUT_S) -> bool:
        """Whether the worker has started (waiting up to ``timeout_s`` for it); WorkerLost when it could not."""
        if self._starting and self.link.poll(timeout_s):
            worker.started(self.link, NAME, timeout_s=0)
            self._starting = False
        return not self._starting

    def ask(self, question: Ask) -> None:
        if self.busy:
            raise ValueError("identifier: a question is out already, or the worker is starting")
        self._send(question)
        self._out = True

    def use(self, subject: Subject) -> None:
        if self._out and self.link.poll(worker.START_TIMEOUT_S):
            self.answer()
        self._send(subject)

    def answer(self, wait_s: float = 0.0) -> Answer | None:
        try:
            if not self._out or not self.link.poll(wait_s):
                return None
            reply = self.link.recv()
        except (EOFError, OSError) as e:
            raise worker.WorkerLost(f"{NAME} has gone") from e
        self._out = False
        if isinstance(reply, Exception):
            raise worker.WorkerLost(f"{NAME} failed: {reply}")
        return reply

    def _send(self, message: tuple[MarkerSet, Subject] | Ask | Subject) -> None:
        try:
            self.link.send(message)
        except OSError as e:
            raise worker.WorkerLost(f"{NAME} has gone") from e

    def close(self) -> None:
        worker.stop(self.process, self.link)


def _serve(link) -> None:
    """The worker: a SubjectIdentifier of the first message's (marker set, subject; None: none until one is sent),
    answering each :class:`Ask` with its :class:`Answer` (or the text of what failed, as a RuntimeError),
    identifying the subject of each Subject sent from then on, until None or the link closes."""
    markerset, subject = link.recv()
    made = worker.set_up(link, lambda: [None if subject is None else SubjectIdentifier(markerset, subject)])
    if made is None:
        return
    identifier = made[0]
    while True:
        try:
            question = link.recv()
        except (EOFError, OSError):
            return
        if question is None:
            return
        if isinstance(question, Subject):
            identifier = SubjectIdentifier(markerset, question)
            continue
        start = time.perf_counter()
        try:
            reply: Answer | Exception = Answer(
                question.tag, identifier.process(question.points_mm), time.perf_counter() - start
            )
        except Exception as e:  # the pipeline stops asking; the daemon says why
            log.exception("identification failed")
            reply = RuntimeError(f"{type(e).__name__}: {e}")
        link.send(reply)


if __name__ == "__main__":
    # Served by the module imported under its own name: an Answer pickles by that name, which the parent knows.
    importlib.import_module(__spec__.name)._serve(worker.parent_link())
