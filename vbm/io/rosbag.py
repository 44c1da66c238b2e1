"""Images of one topic of a ROS 1 (.bag) or ROS 2 (folder, .db3, .mcap) bag.

Read with ``rosbags`` (pure Python; ROS 1 bags carry their message definitions, ROS 2 bags
are deserialised with the standard ROS 2 types) and converted with ``rosbags-image``
(``sensor_msgs/Image`` in any encoding, ``sensor_msgs/CompressedImage`` JPEG/PNG). Frame
times are the message header stamps relative to the first frame's (the bag's record time
where a header stamp is unset). ``vbm.io.video.FrameReader`` uses this for bag sources.
"""
from __future__ import annotations

from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Callable, Iterator

import numpy as np

from vbm.errors import InputError

IMAGE_TYPES = ("sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage")


def _reader(path: Path) -> Any:
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore
    # ROS 2 bags need a typestore for messages whose definitions they do not embed
    return AnyReader([path], default_typestore=get_typestore(Stores.LATEST))


def image_topics(connections: list[Any]) -> list[str]:
    """Topics of image messages among a bag's connections, sorted."""
    return sorted({c.topic for c in connections if c.msgtype in IMAGE_TYPES})


def _stamp_ns(msg: Any, record_ns: int) -> int:
    st = getattr(getattr(msg, "header", None), "stamp", None)
    ns = int(st.sec) * 1_000_000_000 + int(st.nanosec) if st is not None else 0
    return ns if ns > 0 else int(record_ns)


def _to_bgr(msg: Any, msgtype: str) -> np.ndarray:
    from rosbags.image import ImageConversionError, compressed_image_to_cvimage, image_to_cvimage

    from vbm.io.pixels import to_bgr8 as _to_bgr8
    if msgtype.endswith("CompressedImage"):
        return _to_bgr8(np.asarray(compressed_image_to_cvimage(msg)))
    if str(msg.encoding).lower().startswith("mono"):   # grey stays grey (16 bit is cut to 8 below)
        return _to_bgr8(np.asarray(image_to_cvimage(msg)))
    try:   # colour, Bayer and YUV encodings
        img = image_to_cvimage(msg, "bgr8")
    except ImageConversionError:   # generic 8UC1-like encodings: taken as they are
        img = image_to_cvimage(msg)
    return _to_bgr8(np.ascontiguousarray(img))


class BagTopic:
    """The images of ``topic`` in the bag at ``path``: ``count``, ``width``/``height``, ``fps``, ``items()``."""

    def __init__(self, path: str | Path, topic: str | None):
        self.path = Path(path)
        try:
            with _reader(self.path) as r:
                conns = list(r.connections)
                topics = image_topics(conns)
                if topic is None:
                    if len(topics) != 1:
                        raise InputError(("the bag has no image topics" if not topics else
                                          "the bag has several image topics; choose one with --topic: "
                                          + ", ".join(topics)), path=self.path)
                    topic = topics[0]
                sel = [c for c in conns if c.topic == topic]
                if not sel:
                    have = ", ".join(topics) if topics else "none"
                    raise InputError(f"the bag has no topic {topic}; its image topics: {have}", path=self.path)
                if sel[0].msgtype not in IMAGE_TYPES:
                    raise InputError(f"topic {topic} holds {sel[0].msgtype}, not images; its image topics: "
                                     + (", ".join(topics) or "none"), path=self.path)
                self.topic, self.msgtype = topic, sel[0].msgtype
                self.count = int(sum(c.msgcount for c in sel))
                if self.count == 0:
                    raise InputError(f"topic {topic} has no messages", path=self.path)
                conn, t_rec, raw = next(r.messages(connections=sel))
                msg = r.deserialize(raw, conn.msgtype)
                first = _to_bgr(msg, conn.msgtype)
                self.first_ns = _stamp_ns(msg, t_rec)
                span = (r.end_time - r.start_time) / 1e9
        except InputError:
            raise
        except Exception as err:   # rosbags' reader errors: a broken or unknown bag
            raise InputError(f"cannot read the bag ({type(err).__name__}: {err})", path=self.path) from None
        self.height, self.width = first.shape[:2]
        # the frame rate only estimates expected_frames; times come from the headers
        self.fps = (self.count - 1) / span if self.count > 1 and span > 0 else None
        self.start_time = datetime.fromtimestamp(self.first_ns / 1e9, tz=timezone.utc)

    def items(self) -> Iterator[tuple[int, float, Callable[[], np.ndarray | None]]]:
        """(index, seconds since the first frame, a function decoding the image or None)."""
        with _reader(self.path) as r:
            sel = [c for c in r.connections if c.topic == self.topic]
            for index, (conn, t_rec, raw) in enumerate(r.messages(connections=sel)):
                try:
                    msg = r.deserialize(raw, conn.msgtype)
                except Exception:   # a corrupt message: counted as a failed frame
                    yield index, float("nan"), lambda: None
                    continue

                def load(msg: Any = msg, msgtype: str = conn.msgtype) -> np.ndarray | None:
                    try:
                        return _to_bgr(msg, msgtype)
                    except Exception:   # an undecodable image: counted as a failed frame
                        return None
                yield index, (_stamp_ns(msg, t_rec) - self.first_ns) / 1e9, load
