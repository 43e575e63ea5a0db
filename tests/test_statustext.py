"""STATUSTEXT chunk joining (MAVLink 2 ``id`` / ``chunk_seq``): whole, lost, reordered, stale."""

from __future__ import annotations

from gcs_formation.vehicles.statustext import CHUNK_CHARS, GAP, StatusTextJoiner

LONG = "PreArm: Battery voltage 9.8V is below minimum threshold 10.5V set by BATT_ARM_VOLT"


class Joiner(StatusTextJoiner):
    """The joiner with the arrival times left out, for the tests about the texts."""

    def add(self, *args):
        return [(sev, text) for sev, text, _ in super().add(*args)]

    def flush(self):
        return [(sev, text) for sev, text, _ in super().flush()]


def chunks(text: str) -> list[str]:
    return [text[i : i + CHUNK_CHARS] for i in range(0, len(text), CHUNK_CHARS)]


def test_a_single_message_comes_out_at_once():
    j = Joiner()
    assert j.add(4, "EKF3 IMU0 is using GPS", 0, 0, 0.0) == [(4, "EKF3 IMU0 is using GPS")]


def test_chunks_are_joined_when_the_short_last_one_arrives():
    j = Joiner()
    first, last = chunks(LONG)
    assert len(first) == CHUNK_CHARS and len(last) < CHUNK_CHARS
    assert j.add(2, first, 7, 0, 0.0) == []
    assert j.add(2, last, 7, 1, 0.01) == [(2, LONG)]
    assert j.flush() == []


def test_reordered_chunks_and_interleaved_messages_are_each_joined():
    j = Joiner()
    a, b = chunks(LONG), chunks("x" * 120)
    out = j.add(2, a[1], 1, 1, 0.0) + j.add(6, b[0], 2, 0, 0.0) + j.add(6, "single", 0, 0, 0.0)
    out += j.add(6, b[2], 2, 2, 0.0) + j.add(2, a[0], 1, 0, 0.0) + j.add(6, b[1], 2, 1, 0.0)
    assert out == [(6, "single"), (2, LONG), (6, "x" * 120)]


def test_a_lost_middle_chunk_is_marked_not_hidden():
    j = Joiner()
    a = chunks("y" * 130)
    assert j.add(3, a[0], 5, 0, 0.0) == [] and j.add(3, a[2], 5, 2, 0.0) == []
    assert j.flush() == [(3, a[0] + GAP + a[2])]


def test_a_message_whose_end_never_comes_is_released_marked_after_the_timeout():
    j = Joiner(timeout_s=1.0)
    first = chunks(LONG)[0]
    assert j.add(2, first, 9, 0, 10.0) == []
    assert j.add(6, "later", 0, 0, 10.5) == [(6, "later")]  # not stale yet
    assert j.add(6, "much later", 0, 0, 11.5) == [(2, first + GAP), (6, "much later")]


def test_a_flood_of_unfinished_ids_keeps_only_a_few_pending():
    j = Joiner(timeout_s=1e9)
    released = []
    for msg_id in range(1, 101):
        released += j.add(6, "z" * CHUNK_CHARS, msg_id, 0, float(msg_id))
    assert len(released) == 100 - len(j.flush())
    assert len(released) >= 90 and all(text.endswith(GAP) for _, text in released)


def test_a_joined_message_dates_from_its_first_chunk():
    j = StatusTextJoiner(timeout_s=1.0)
    first, last = chunks(LONG)
    assert j.add(2, first, 3, 0, 5.0) == []
    assert j.add(2, last, 3, 1, 5.2) == [(2, LONG, 5.0)]
    assert j.add(2, first, 4, 0, 6.0) == []  # its end is lost: released at the next text, dated 6.0
    assert j.add(6, "next", 0, 0, 7.5) == [(2, first + GAP, 6.0), (6, "next", 7.5)]


def test_a_duplicated_chunk_after_completion_is_not_a_new_fragment():
    j = Joiner(timeout_s=1.0)
    first, last = chunks(LONG)
    assert j.add(2, first, 3, 0, 0.0) == [] and j.add(2, last, 3, 1, 0.0) == [(2, LONG)]
    assert j.add(2, last, 3, 1, 0.1) == []  # the same datagram twice
    assert j.flush() == []
    assert j.add(2, first, 3, 0, 5.0) == [] and j.add(2, last, 3, 1, 5.0) == [(2, LONG)]  # id reused later
