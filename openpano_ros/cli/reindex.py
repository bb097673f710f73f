"""`openpano reindex BAG`: complete a rosbag2 recording that was cut off, as ``ros2 bag reindex`` does.

  openpano reindex BAG

BAG is a rosbag2 folder whose recording was killed, ran out of disk or was damaged: a torn MCAP
(no summary or footer), damaged chunks or sqlite3 pages, a write-ahead log not merged, a missing or
stale ``metadata.yaml``. What it holds is read as replay reads it (up to the last complete
message, skipping what is damaged, one warning saying what was lost), written again as one
complete storage file of the same kind with its index and ``metadata.yaml``, and put in place of
the bag's storage files. Topic definitions, type hashes, QoS profiles and log times are kept; the
bag is then readable by every rosbag2 reader. Needs free disk space for one more copy of the bag.
"""
from __future__ import annotations

import argparse
import os
import shutil
import tempfile
from pathlib import Path

from openpano_ros.ros.bag_io import BagReader
from openpano_ros.ros.bag_recovery import storage_files
from openpano_ros.ros.bag_writer import BagWriter, QosProfile


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser('reindex', help='complete a cut-off rosbag2 recording (index, metadata.yaml)',
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument('bag', metavar='BAG', help='rosbag2 folder (MCAP or sqlite3)')
    p.set_defaults(func=run)


def qos_profiles(conn) -> list[QosProfile]:
    """The offered QoS of a rosbags connection as the writer takes it."""
    return [QosProfile(reliability=q.reliability.name.lower(), durability=q.durability.name.lower(),
                       depth=int(q.depth), history=q.history.name.lower())
            for q in getattr(conn.ext, 'offered_qos_profiles', [])]


def reindex(bag: Path) -> tuple[int, int, str]:
    """Rewrite `bag` complete; returns (messages, topics, storage)."""
    files = storage_files(bag) if bag.is_dir() else []
    kinds = {f.suffix for f in files}
    if len(kinds) != 1:
        raise ValueError(f'{bag}: not a rosbag2 folder with .mcap or .db3 storage files '
                         f'({"both kinds" if kinds else "none found"})')
    storage = 'mcap' if kinds == {'.mcap'} else 'sqlite3'
    scratch = Path(tempfile.mkdtemp(prefix=f'.{bag.name}.reindex-', dir=bag.parent))
    try:
        writer = BagWriter(scratch / bag.name, storage)
        try:
            topics, messages = {}, 0
            with BagReader(bag) as reader:
                for conn, log_ns, raw in reader.messages():
                    key = (conn.topic, conn.msgtype)
                    if key not in topics:
                        topics[key] = writer.add_topic(conn.topic, conn.msgtype, qos_profiles(conn) or None,
                                                       msgdef=conn.msgdef.data or None, type_hash=conn.digest or None)
                    writer.write(topics[key], log_ns, bytes(raw))
                    messages += 1
        finally:
            writer.close()
        new = writer.file
        for old in files:
            for suffix in ('-wal', '-shm'):  # (a log beside the old file would be read into the new one)
                Path(f'{old}{suffix}').unlink(missing_ok=True)
        os.replace(new, bag / new.name)
        for old in files:
            if old.name != new.name:
                old.unlink()
        os.replace(writer.path / 'metadata.yaml', bag / 'metadata.yaml')
        (bag / 'metadata.yaml.tmp').unlink(missing_ok=True)  # a writer killed while it replaced metadata.yaml
    finally:
        shutil.rmtree(scratch, ignore_errors=True)
    return messages, len(topics), storage


def run(args: argparse.Namespace) -> int:
    bag = Path(args.bag)
    if not bag.exists():
        raise FileNotFoundError(f'bag not found: {bag}')
    messages, topics, storage = reindex(bag)
    print(f'reindex {bag}: {messages} messages on {topics} topics, one {storage} file with its index and '
          f'metadata.yaml')
    return 0
