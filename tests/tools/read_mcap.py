"""Independent check of a strata recording: reads DIR/recording.mcap with the
`mcap` Python package (not the Rust crate the launcher writes with) and prints JSON:
messages per topic, message encodings, and the seq and time of the last State decoded
from its JSON channel.

    python3 tests/tools/read_mcap.py recording.mcap
"""
import json
import sys

from mcap.reader import make_reader


def main(path):
    topics, encodings, last_state = {}, {}, None
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        for schema, channel, message in reader.iter_messages():
            topics[channel.topic] = topics.get(channel.topic, 0) + 1
            encodings[channel.topic] = channel.message_encoding
            if channel.topic == "json/strata/lwr/state":
                last_state = json.loads(message.data)
        metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
    print(json.dumps({
        "topics": topics,
        "encodings": encodings,
        "last_state": {"seq": last_state["seq"], "time": last_state["time"]} if last_state else None,
        "statistics_messages": summary.statistics.message_count if summary and summary.statistics else None,
        "metadata": metadata,
    }))


if __name__ == "__main__":
    main(sys.argv[1])
