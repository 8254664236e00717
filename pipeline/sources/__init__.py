"""Recording formats. One module (libero.py) or package (droid/, robosuite/) per format, each with one `Source`
subclass (see base.py) as its entry.

The registry maps `pipeline ingest <name>` to "module:Class"; modules are imported only when used, so a
format's heavy dependencies (robosuite, tfrecord, rosbags, lerobot) load only for that format.
"""

from __future__ import annotations

import importlib

from common.exitcodes import BadInput

SOURCES: dict[str, str] = {
    "libero": "pipeline.sources.libero:LiberoSource",
    "robosuite": "pipeline.sources.robosuite:RobosuiteSource",
    "droid": "pipeline.sources.droid:DroidSource",
    "lerobot": "pipeline.sources.lerobot:LeRobotSource",
    "rosbag": "pipeline.sources.rosbag:RosbagSource",
}


def get_source_class(name: str):
    try:
        target = SOURCES[name]
    except KeyError:
        raise BadInput(f"unknown source {name!r}; choose one of {sorted(SOURCES)}") from None
    module, cls = target.split(":")
    return getattr(importlib.import_module(module), cls)
