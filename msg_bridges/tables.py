"""sensor_msgs/PointCloud2 -> the graph's typed tables, validated (one decode path per table topic).

A node receives its tables from whatever publishes on the topic, not necessarily the graph's own
node: every message is decoded here before it touches any of the node's state, and anything that
is not a valid table of its topic (header stamp, fields, datatypes, sizes, values: see
:func:`cyberloc_ros.tables.check_table`) raises :class:`~cyberloc_ros.tables.TableError` and
nothing else.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from cyberloc_ros.tables import TABLE_TOPICS, TableError, TableLimits, check_table, table_dtypes, table_row_cap
from msg_bridges.errors import BridgeError
from msg_bridges.pointcloud import pointcloud2_to_table
from msg_bridges.time import msg_stamp_ns

__all__ = ["TableMessage", "table_from_pointcloud2"]


@dataclass(frozen=True, eq=False)
class TableMessage:
    """A received table that passed every check: the message's header, its stamp (ns) and its rows."""

    header: Any
    stamp_ns: int
    topic: str
    table: np.ndarray


def _descriptor_dtype(msg: Any, dtypes: tuple[np.dtype, ...]) -> np.dtype:
    """Of a features topic's dtypes, the one whose descriptor datatype the message carries (else the first)."""
    for f in msg.fields:
        if str(f.name) == "desc":
            for dt in dtypes:
                if (int(f.datatype), int(f.count)) == ((2 if dt["desc"].base == np.uint8 else 7),
                                                      dt["desc"].shape[0]):
                    return dt
    return dtypes[0]


def table_from_pointcloud2(msg: Any, topic: str, limits: TableLimits = TableLimits()) -> TableMessage:
    """The validated table of a PointCloud2 received on `topic`; TableError (with a reason) for anything else.

    Checked in order, so an absurd message is refused before any allocation proportional to what it
    claims: the header stamp (a valid, non-zero ROS time), the fields (exactly the topic's schema),
    height, point_step, row_step and data length, the row cap of the topic, then every value.
    """
    if topic not in TABLE_TOPICS:
        raise TableError(f"{topic!r} is not a table topic of the graph", topic=topic, reason="topic")
    try:
        stamp = msg_stamp_ns(msg.header)
        if stamp == 0:
            raise TableError(f"{topic}: header stamp is zero (not set); every table carries its frame's stamp",
                             topic=topic, field="header.stamp", reason="stamp")
        dtypes = table_dtypes(topic, limits)
        dtype = _descriptor_dtype(msg, dtypes) if len(dtypes) > 1 else dtypes[0]
        table = pointcloud2_to_table(msg, dtype, max_rows=table_row_cap(topic, limits), what=topic)
    except BridgeError as err:
        text = str(err) if str(err).startswith(topic) else f"{topic}: {err}"
        raise TableError(text, topic=topic, reason=err.reason) from err
    except (AttributeError, TypeError, ValueError, OverflowError) as err:
        if isinstance(err, TableError):
            raise
        # a message object without the PointCloud2 fields (or with values of the wrong types)
        raise TableError(f"{topic}: not a sensor_msgs/PointCloud2 table ({type(err).__name__}: {err})",
                         topic=topic, reason="layout") from err
    check_table(table, topic, limits, stamp_ns=stamp)
    return TableMessage(header=msg.header, stamp_ns=stamp, topic=topic, table=table)
