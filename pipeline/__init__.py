"""Data stage of the GWM-VLA stack: ingest recordings into sharded datasets, cache VGGT-Omega tokens,
and serve training windows."""

SCHEMA_VERSION = 1
