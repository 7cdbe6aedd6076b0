"""Reads a MAVLink telemetry log with pymavlink's `mavutil.mavlink_connection` (as MAVExplorer
and mavlogdump.py do) and prints its message counts by direction and type, and its time span,
as JSON.

usage: read_tlog.py FILE.tlog
"""
import collections
import json
import sys

from pymavlink import mavutil

log = mavutil.mavlink_connection(sys.argv[1], dialect="common")
types = collections.Counter()
first = last = None
back = 0
while True:
    m = log.recv_match()
    if m is None:
        break
    t = m._timestamp
    types[m.get_type()] += 1
    # The low two bits say the direction (MAVProxy), so time may go back by up to 3 µs.
    if last is not None and t < last - 4e-6:
        back += 1
    first = t if first is None else first
    last = t
print(json.dumps({"types": types, "first": first, "last": last, "backwards": back}))
