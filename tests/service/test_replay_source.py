"""A recorded session as a replay's source (:mod:`mocapd.daemon.service.replay_source`): each frame set with the
``identification_age`` its recorded ``markers`` had, and whether the session records them at all (a session of wire
protocol 1.4 or before does not: its answers are taken as they come)."""

from __future__ import annotations

import dataclasses
import threading

import pytest
from message_support import labelled_markers
from record_support import centroids, frame_set, manifest, published

from mocapd.daemon.io.record.session import SessionReader, SessionWriter
from mocapd.daemon.service.replay_source import frame_sets, records_identification
from mocapd.daemon.wire import messages

AGES = {3: 0, 7: 4, 8: 11}
"""The frame sets (of 0 to 9) in which an identification's answer was taken, and how many frame sets after its
question; frame set 5 was recorded with no message at all."""


def _session(path, schema_version: str) -> SessionReader:
    w = SessionWriter(path, manifest(("cam0",), schema_version=schema_version))
    for k in range(10):
        fs = frame_set(k, (centroids("cam0", k),), ("cam0",))
        if k == 5:
            w.write_frame_set(fs, [])
            continue
        pose, _ = published(fs, seed=k)
        labelled = dataclasses.replace(labelled_markers(), identification_age=AGES.get(k))
        w.write_frame_set(fs, [pose, messages.markers(fs, labelled, t_publish_ns=fs.t_complete_ns)])
    w.close()
    return SessionReader(path)


@pytest.mark.parametrize("version, records", [("1.5", True), ("1.12", True), ("2.0", True), ("1.4", False)])
def test_a_session_records_where_answers_were_taken_from_wire_protocol_1_5(tmp_path, version, records):
    assert records_identification(_session(tmp_path / "s", version)) is records


def test_each_frame_set_comes_with_the_identification_age_its_markers_had(tmp_path):
    session = _session(tmp_path / "s", messages.SCHEMA_VERSION)
    got = list(frame_sets(session, ("cam0",), speed=None, stopping=threading.Event()))
    assert [fs.frame for fs, _, _ in got] == list(range(10))
    assert [age for _, _, age in got] == [AGES.get(k) for k in range(10)]
