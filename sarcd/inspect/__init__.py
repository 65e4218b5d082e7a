"""The traffic inspected: candump log format, DBC decoding, bus statistics, log to record."""
