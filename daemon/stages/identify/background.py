"""Identification off the frame path (issue 22): the subject's identification from nothing
(:class:`.acquire.SubjectIdentifier`, 10–20 ms of Python for 40 markers) in a worker process of its own, so that the
processing worker keeps publishing every frame set while a subject is acquired.

:class:`Identifiers` hands the points of one frame to the identifier and gives its labels back later, tagged with
what was asked: :class:`InProcess` at once (the offline commands and the tests, where every frame set waits for its
labels and the result is the same for the same frames), :class:`InWorker` from ``python -m`` this module, one
request at a time, under the normal scheduler (its work is behind the frame path's, never before it), its answer
taken :data:`DELAY_FRAMES` frame sets after the question, or as soon after as it comes (never waited for). The
pipeline (:class:`.pipeline.MarkerPipeline`) takes it on to the frame it has reached by tracking the frames in
between again.

The worker's link (:data:`IDENTIFICATION`, :mod:`mocapd.daemon.core.link`): it is set up from a :class:`Start`, then
each :class:`Ask` has one reply, its :class:`Answer` or :class:`Failed`; a :class:`UseSubject` has none.
"""

from __future__ import annotations

import dataclasses
import importlib
import logging
import time
from typing import Any, Protocol

import numpy as np

from mocapd.daemon.core import link, realtime, worker
from mocapd.daemon.stages.model.markerset import MarkerSet
from mocapd.daemon.stages.model.subject import Subject

from .acquire import Identification, SubjectIdentifier

log = logging.getLogger(__name__)

NAME = "the identification worker"
DELAY_FRAMES = 4
"""A worker's answer is taken this many frame sets after its question at the earliest: at 200 Hz 20 ms, about what
an identification of 40 markers takes on one core (10-20 ms), so that it is seldom late (a late answer is taken
when it comes: the frame sets go on meanwhile)."""


IDENTIFICATION = link.Protocol("the identification link", b"MIDN", 1)
"""The messages between the processing stage and its identification worker."""


@IDENTIFICATION.message(16, markerset=link.PICKLED, subject=link.PICKLED)
@dataclasses.dataclass(frozen=True)
class Start:
    """What the worker sets up from: the marker set, and the subject (None: none until a :class:`UseSubject`)."""

    markerset: MarkerSet
    subject: Subject | None


@IDENTIFICATION.message(17, tag=link.PICKLED, points_mm=link.Array(ndim=2))
@dataclasses.dataclass(frozen=True, eq=False)
class Ask:
    """Identify ``points_mm`` (N, 3) mm (NaN rows: left out), for the frame the asker calls ``tag``."""

    tag: Any
    points_mm: np.ndarray


@IDENTIFICATION.message(18, subject=link.PICKLED)
@dataclasses.dataclass(frozen=True)
class UseSubject:
    """Identify ``subject`` from now on."""

    subject: Subject


@IDENTIFICATION.message(32, tag=link.PICKLED, found=link.PICKLED)
@dataclasses.dataclass(frozen=True, eq=False)
class Answer:
    """The labels of :class:`Ask` ``tag``, found in ``seconds`` of the identifier's time."""

    tag: Any
    found: Identification
    seconds: float


@IDENTIFICATION.message(33)
@dataclasses.dataclass(frozen=True)
class Failed:
    """The reply to an :class:`Ask` that failed (or to a message the worker could not read): the text of why."""

    reason: str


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
        self.process, self.link = worker.spawn(__name__, IDENTIFICATION)
        realtime.normal(self.process.pid)  # spawned by a real-time process: behind the frame path
        self._starting, self._out = True, False
        self.delay_frames = DELAY_FRAMES
        try:
            self._send(Start(markerset, subject))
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
        self._send(UseSubject(subject))

    def answer(self, wait_s: float = 0.0) -> Answer | None:
        try:
            if not self._out or not self.link.poll(wait_s):
                return None
            reply = self.link.recv()
        except (EOFError, OSError) as e:
            raise worker.WorkerLost(f"{NAME} has gone") from e
        except link.LinkError as e:
            raise worker.WorkerLost(f"{NAME} answered what does not read: {e}") from e
        self._out = False
        if isinstance(reply, Failed):
            raise worker.WorkerLost(f"{NAME} failed: {reply.reason}")
        if not isinstance(reply, Answer):
            raise worker.WorkerLost(f"{NAME} answered with a {type(reply).__name__}")
        return reply

    def _send(self, message: Start | Ask | UseSubject) -> None:
        try:
            self.link.send(message)
        except OSError as e:
            raise worker.WorkerLost(f"{NAME} has gone") from e

    def close(self) -> None:
        worker.stop(self.process, self.link)


def _serve(link_: link.Link) -> None:
    """The worker: a SubjectIdentifier of the :class:`Start` it is sent first (none while its subject is None),
    answering each :class:`Ask` with its :class:`Answer` (or :class:`Failed` with the text of what failed),
    identifying the subject of each :class:`UseSubject` from then on, until :class:`~mocapd.daemon.core.link.Stop`
    or the link closes. A message it cannot read is answered with :class:`Failed`."""
    made = worker.set_up(
        link_,
        Start,
        lambda start: [
            start.markerset,
            None if start.subject is None else SubjectIdentifier(start.markerset, start.subject),
        ],
    )
    if made is None:
        return
    markerset, identifier = made
    while True:
        try:
            message = link_.recv()
        except (EOFError, OSError):
            return
        except link.LinkError as e:
            log.error("%s", e)
            link_.send(Failed(str(e)))
            continue
        if isinstance(message, link.Stop):
            return
        if isinstance(message, UseSubject):
            identifier = SubjectIdentifier(markerset, message.subject)
            continue
        start = time.perf_counter()
        try:
            if not isinstance(message, Ask):
                raise TypeError(f"a {type(message).__name__} is not a question")
            reply: Answer | Failed = Answer(
                message.tag, identifier.process(message.points_mm), time.perf_counter() - start
            )
        except Exception as e:  # the pipeline stops asking; the daemon says why
            log.exception("identification failed")
            reply = Failed(f"{type(e).__name__}: {e}")
        try:
            data = IDENTIFICATION.encode(reply)
        except Exception as e:  # labels that do not pickle
            data = IDENTIFICATION.encode(Failed(f"its answer did not encode: {type(e).__name__}: {e}"))
        link_.send_bytes(data)


if __name__ == "__main__":
    # Served by the module imported under its own name: what its messages pickle (a tag, the labels found) is
    # then of the modules the parent knows.
    _module = importlib.import_module(__spec__.name)
    _module._serve(worker.parent_link(_module.IDENTIFICATION))
