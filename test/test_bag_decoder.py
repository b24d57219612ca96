"""``StampedDecoder``: a camera_info that only changed its stamp is not decoded again.

Every answer must equal ``BagMessage.decode`` (compared through the CDR bytes it serialises to,
padding included), whatever changed between two messages: nothing, the stamp (positive,
negative, a carry of nanoseconds), the calibration, the frame_id (and so the length), the byte
order, the topic or the type.
"""

from __future__ import annotations

import itertools
from typing import Any

import numpy as np
import pytest

from tri_node.bag import (
    CAMERA_INFO,
    POINT_CLOUD2,
    BagError,
    BagMessage,
    StampedDecoder,
    messages,
    typestore,
)

P = np.array([[500.0, 0.0, 320.0, 0.0], [0.0, 500.0, 240.0, 0.0], [0.0, 0.0, 1.0, 0.0]])


def _message(msg: Any, *, topic: str = "/left/camera_info", little: bool = True) -> BagMessage:
    msgtype = CAMERA_INFO if hasattr(msg, "p") else POINT_CLOUD2
    if not hasattr(msg, "header"):
        msgtype = "std_msgs/msg/String"
    data = typestore().serialize_cdr(msg, msgtype, little_endian=little)
    return BagMessage(topic, msgtype, 0, bytes(data))


def _info(stamp_sec: int, nanosec: int = 0, *, P: np.ndarray = P, frame_id: str = "left") -> Any:
    info = messages.camera_info(P, stamp=0, frame_id=frame_id, width=640, height=480)
    head = info.header
    stamp = type(head.stamp)(sec=stamp_sec, nanosec=nanosec)
    return messages.with_header(info, type(head)(stamp=stamp, frame_id=head.frame_id))


def _same(decoded: Any, message: BagMessage, little: bool = True) -> bool:
    again = typestore().serialize_cdr(decoded, message.msgtype, little_endian=little)
    return bytes(again) == message.data


@pytest.mark.parametrize("little", [True, False])
def test_every_answer_equals_a_full_decode(little: bool) -> None:
    P2 = P.copy()
    P2[0, 3] = -50.0
    infos = [
        _info(10),
        _info(10),  # identical bytes
        _info(11),
        _info(12, 999_999_999),
        _info(-3, 5),  # a negative stamp (int32 sec)
        _info(13, P=P2),  # a new calibration: decoded
        _info(14, P=P2),
        _info(15, P=P2, frame_id="left_optical"),  # longer frame_id: decoded
        _info(16, P=P2, frame_id="left_optical"),
    ]
    decoder = StampedDecoder()
    answers = []
    for info in infos:
        message = _message(info, little=little)
        answer = decoder.decode(message)
        assert _same(answer, message, little)
        assert messages.stamp_ns(answer) == messages.stamp_ns(message.decode())
        answers.append(answer)
    # The reuse did happen: unchanged calibrations share the decoded arrays.
    shared = [a.p is b.p for a, b in itertools.pairwise(answers)]
    assert shared == [True, True, True, True, False, True, False, True]
    assert answers[1] is answers[0]  # same bytes: the same message
    assert answers[2] is not answers[1] and answers[2].header.stamp.sec == 11


def test_topics_types_and_byte_orders_are_kept_apart() -> None:
    decoder = StampedDecoder()
    left = _message(_info(1), topic="/left/camera_info")
    right = _message(_info(1, P=2 * P), topic="/right/camera_info")
    for message in (left, right, left, right):
        assert _same(decoder.decode(message), message)
    big = _message(_info(2), little=False)
    assert _same(decoder.decode(big), big, little=False)
    after = _message(_info(3))
    assert _same(decoder.decode(after), after)


def test_messages_without_a_header_are_always_decoded() -> None:
    text = typestore().types["std_msgs/msg/String"]
    decoder = StampedDecoder()
    # Two strings whose bytes differ only where a stamp would be: never taken as one.
    first = _message(text(data="abcd_same_tail"))
    second = _message(text(data="wxyz_same_tail"))
    assert first.data[12:] == second.data[12:] and first.data[4:12] != second.data[4:12]
    assert decoder.decode(first).data == "abcd_same_tail"
    assert decoder.decode(second).data == "wxyz_same_tail"


def test_a_corrupt_message_raises_as_decode_does() -> None:
    decoder = StampedDecoder()
    good = _message(_info(1))
    assert _same(decoder.decode(good), good)
    truncated = BagMessage(good.topic, good.msgtype, 0, good.data[:40])
    with pytest.raises(BagError, match="cannot decode"):
        decoder.decode(truncated)
    # An unknown encapsulation with the old tail is decoded, not reused.
    odd = BagMessage(good.topic, good.msgtype, 0, b"\x00\x03\x00\x00" + good.data[4:])
    with pytest.raises(BagError):
        decoder.decode(odd)


@pytest.mark.parametrize("little", [True, False])
def test_decode_stamped_gives_every_stamp_and_builds_nothing_for_a_repeat(little: bool) -> None:
    P2 = P.copy()
    P2[1, 3] = 7.0
    infos = [
        _info(10),
        _info(11),
        _info(12, 999_999_999),
        _info(-3, 5),
        _info(13, P=P2),  # a new calibration: decoded
        _info(14, P=P2),
        _info(15, P=P2, frame_id="left_optical"),  # decoded
    ]
    decoder = StampedDecoder()
    answers = []
    for info in infos:
        message = _message(info, little=little)
        stamp, answer = decoder.decode_stamped(message)
        full = message.decode()
        assert stamp == messages.stamp_ns(full)
        # Everything but the header is the message's own; the header is that of the first
        # message of the run (the same object is handed out again).
        head = type(full.header)(answer.header.stamp, answer.header.frame_id)
        assert _same(messages.with_header(full, head), _message(answer, little=little), little)
        assert answer.header.frame_id == full.header.frame_id
        answers.append(answer)
    same = [a is b for a, b in itertools.pairwise(answers)]
    assert same == [True, True, True, False, True, False]
    # decode() after decode_stamped() still gives the message with its own stamp.
    last = _message(_info(16, P=P2, frame_id="left_optical"), little=little)
    assert _same(decoder.decode(last), last, little)
