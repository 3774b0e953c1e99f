"""Open an MCAP file written by ntr with the Python `mcap` tools (what Foxglove users have).

Usage: python3 read_mcap.py FILE.mcap
Prints one line per topic: `<topic> <schema> <message count>`, then decodes the first
/cam/front/image (foxglove.CompressedImage, via mcap-protobuf-support) and prints
`decoded <topic> <format> <W>x<H>` (the size read from the PNG/JPEG header), then decodes
the first message of every protobuf topic and prints `protobuf <topic> <message type>`
(with the entity count for a SceneUpdate and the pose count for a PosesInFrame).
"""
import struct
import sys
from collections import Counter

from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory


def image_size(data: bytes, fmt: str):
    if data[:8] == b"\x89PNG\r\n\x1a\n":
        w, h = struct.unpack(">II", data[16:24])
        return w, h
    i = 2  # JPEG: walk the markers to the first SOFn
    while i < len(data):
        marker, length = data[i + 1], struct.unpack(">H", data[i + 2 : i + 4])[0]
        if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):
            h, w = struct.unpack(">HH", data[i + 5 : i + 9])
            return w, h
        i += 2 + length
    raise ValueError(f"cannot read {fmt} size")


def main(path: str) -> int:
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None, "no summary section"
        counts = Counter()
        names = {}
        proto = set()
        for schema, channel, _message in reader.iter_messages():
            if channel.message_encoding == "protobuf":
                proto.add(channel.topic)
            counts[channel.topic] += 1
            names[channel.topic] = schema.name if schema else "(none)"
        for topic in sorted(counts):
            print(topic, names[topic], counts[topic])
        f.seek(0)
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for _schema, channel, _message, img in reader.iter_decoded_messages(topics=["/cam/front/image"]):
            w, h = image_size(img.data, img.format)
            print(f"decoded {channel.topic} {img.format} {w}x{h}")
            break
        else:
            print("no /cam/front/image message", file=sys.stderr)
            return 1
        f.seek(0)
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        first = {}
        for _schema, channel, _message, msg in reader.iter_decoded_messages(topics=sorted(proto)):
            if channel.topic not in first:
                first[channel.topic] = msg
        for topic in sorted(first):
            msg = first[topic]
            name = type(msg).__name__
            extra = ""
            if name == "SceneUpdate":
                extra = f" entities {len(msg.entities)}"
            elif name == "PosesInFrame":
                extra = f" poses {len(msg.poses)} frame {msg.frame_id}"
            print(f"protobuf {topic} {name}{extra}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1]))
